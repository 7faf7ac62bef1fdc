"""Does the policy-gradient direction raise the return? Finite differences along it (issue 28, brief item 2).

At the untrained residual policy of a config (its base exactly, the action layer zeroed), one big
batch of stochastic rollouts (``--engagements`` engagements, one whole episode each, through the
training VecEnv and the residual wrapper: the same plumbing as training) gives Monte Carlo
policy-gradient estimates of the action layer's parameters (the only ones with a non-zero gradient
at a zeroed action layer), with the per-decision mean return as baseline:

* ``team, gamma=1``: advantages from the undiscounted team return-to-go: the gradient of the
  episode's expected (undiscounted) return, the quantity the evaluation measures;
* ``team, gamma=G``: the discounted return-to-go (PPO's objective with the config's gamma);
* in P0 also ``slot rule before the fix``: the return-to-go that stops at the defender's death
  (what the VecEnv credited a slot with before issue 28's fix).

Each direction is normalised and the deterministic policy's return J (mean undiscounted team
return over ``--eval-engagements`` fixed engagements, P2 deterministic; in P0 the same P0 draws for
every step size, paired) is evaluated at theta + eps * d for each eps of ``--eps``. Two
independent half-batches give the direction's cosine (its noise).

    python benchmarks/issue28/pg_direction.py --config ppo_shared_small --set env.mode=P2
    python benchmarks/issue28/pg_direction.py --config ppo_finetune_student_small --pretrain \
        --set pretrain.controller=runs/dagger_mpc_early_small/policy.pt --set anchor=null --engagements 64

With ``--pretrain`` the start is the behaviour-cloned policy (its action layer is not zero, so
every layer has a gradient; the directions are still those of the action layer's parameters). The
clone is fitted on ``pretrain.decisions`` decisions of the ``--engagements`` engagements: keep the
config's 240 decisions (whole episodes), or the clone never sees the end of an engagement.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="ppo_shared_small")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--engagements", type=int, default=256)
    ap.add_argument("--eval-engagements", type=int, default=128)
    ap.add_argument("--eps", default="0.05,0.1,0.2")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pretrain", action="store_true",
                    help="behaviour-clone the config's pretrain.controller first (the fine-tuning start)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    from train.config import load_train_config
    from train.trainers.sb3 import _make_env, build_model, pretrain

    cfg = load_train_config(a.config, [f"n_envs={a.engagements}", *a.set])
    venv = _make_env(cfg)
    model = build_model(cfg, venv, None)
    raw = venv
    while hasattr(raw, "venv"):
        raw = raw.venv
    m, n_dec, mode = raw.n_defenders, raw.config.n_decisions, raw.config.mode
    if a.pretrain:
        info = pretrain(model, venv, cfg)
        print(f"behaviour cloning: {info}")
    gamma = float(model.gamma)
    pol = model.policy
    t0 = time.perf_counter()
    venv.seed(a.seed)
    obs = venv.reset()
    obs_l, A, R, ALIVE = [], [], [], []
    sim = raw.simulator
    over = np.zeros(a.engagements * m, bool)  # the slot's engagement ended (then it auto-resets: left out)
    for _ in range(n_dec):
        ALIVE.append((sim.state.defender_alive.reshape(-1).numpy().copy() if mode in ("P0", "P3")
                      else np.ones(a.engagements * m, bool)) & ~over)
        with torch.no_grad():
            act, _, _ = pol(torch.as_tensor(obs))
        act = act.numpy()
        obs_l.append(obs)
        A.append(act)
        obs, rew, done, _ = venv.step(np.clip(act, -1, 1))
        R.append(np.where(over, 0.0, rew))
        over |= done
    assert over.all(), "one whole episode per engagement within n_decisions"
    R, ALIVE = np.stack(R), np.stack(ALIVE)  # (T, slots): every slot the team reward
    print(f"rollout: {a.engagements} engagements x {n_dec} decisions in {time.perf_counter() - t0:.0f} s; "
          f"stochastic mean return {R.sum(0).mean():+.4f}")

    def returns(g: float, slot_rule: bool) -> np.ndarray:
        out = np.zeros_like(R)
        nxt = np.zeros(R.shape[1])
        for t in range(len(R) - 1, -1, -1):
            r = R[t] * ALIVE[t] if slot_rule else R[t]
            nxt = np.where(ALIVE[t] | ~slot_rule, r + g * nxt, 0.0)  # after the end R is 0
            out[t] = nxt
        return out

    obs_t = torch.as_tensor(np.stack(obs_l)).reshape(-1, obs_l[0].shape[-1])
    act_t = torch.as_tensor(np.stack(A)).reshape(-1, A[0].shape[-1])
    params = [pol.action_net.weight, pol.action_net.bias]

    def direction(G: np.ndarray, half: slice | None = None) -> torch.Tensor:
        adv = G - G.mean(1, keepdims=True)  # baseline: the mean return-to-go at that decision
        w = ALIVE.astype(np.float64)       # a dead defender's action does nothing: left out
        if half is not None:
            mask = np.zeros(G.shape[1], bool)
            eng = np.arange(G.shape[1]) // m
            mask[(eng % 2) == (0 if half == "a" else 1)] = True
            w = w * mask[None]
        adv_t = torch.as_tensor((adv * w).reshape(-1), dtype=torch.float32)
        dist = pol.get_distribution(obs_t)
        lp = dist.log_prob(act_t)
        loss = -(adv_t * lp).sum() / float(w.sum())
        grads = torch.autograd.grad(loss, params)
        d = -torch.cat([g.flatten() for g in grads])
        return d / d.norm()

    base = [p.detach().clone() for p in params]

    def set_params(vec: torch.Tensor) -> None:
        i = 0
        with torch.no_grad():
            for p, b in zip(params, base):
                p.copy_(b + vec[i : i + p.numel()].reshape(p.shape))
                i += p.numel()

    def J() -> float:
        venv.seed(a.seed + 10_000)
        ob = venv.reset()
        tot = np.zeros(raw.num_envs)
        done_ = np.zeros(raw.num_envs, bool)
        for _ in range(n_dec):
            with torch.no_grad():
                act = pol.get_distribution(torch.as_tensor(ob)).distribution.mean.numpy()
            ob, rew, done, _ = venv.step(np.clip(act, -1, 1))
            tot += np.where(done_, 0.0, rew)
            done_ |= done
        return float(tot.reshape(-1, m)[:, 0][: a.eval_engagements].mean())

    rules = [("team, gamma=1", 1.0, False), (f"team, gamma={gamma}", gamma, False)]
    if mode in ("P0", "P3"):
        rules.append((f"slot rule before the fix, gamma={gamma}", gamma, True))
    n_par = sum(p.numel() for p in params)
    j0 = J()
    print(f"J(theta_0) deterministic = {j0:+.5f} (mean undiscounted team return over the evaluation engagements)")
    eps = [float(x) for x in a.eps.split(",")]
    for name, g, slot in rules:
        G = returns(g, slot)
        d = direction(G)
        cos = float(direction(G, "a") @ direction(G, "b"))
        row = []
        for e in eps:
            set_params(e * d)
            jp = J()
            set_params(-e * d)
            jm = J()
            row.append(f"eps {e}: J(+) - J0 {jp - j0:+.5f}, J(-) - J0 {jm - j0:+.5f}")
        set_params(torch.zeros(n_par))
        print(f"{name}: half-batch cosine {cos:+.3f}; " + "; ".join(row))
    d1, d2 = direction(returns(1.0, False)), direction(returns(gamma, False))
    print(f"cosine(gamma=1 direction, gamma={gamma} direction) = {float(d1 @ d2):+.3f}")
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
