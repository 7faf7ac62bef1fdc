#!/bin/bash
# controlled runs after ft_student collapsed (0.82 -> 0.00 by 1e5): one knob each, 1e5 timesteps
cd /work/wt28 && export PYTHONPATH=$PWD
SET="--set pretrain.controller=runs/dagger_mpc_early_small/policy.pt --set anchor.controller=runs/dagger_mpc_early_small/policy.pt --set total_timesteps=1e5 --set anchor.decay_timesteps=2e5 --set eval.freq=5e4 --set checkpoint.freq=5e4 --set select.layouts=16 --set select.runs=8"
nohup /work/main/.venv/bin/python -m train.cli train --config ppo_finetune_student_small $SET --set algo_kwargs.learning_rate=1e-5 --out runs/ft_lr1e-5 > logs/ft_lr1e-5.log 2>&1 &
nohup /work/main/.venv/bin/python -m train.cli train --config ppo_finetune_student_small $SET --set anchor.coef=10 --out runs/ft_anchor10 > logs/ft_anchor10.log 2>&1 &
# after the AnchorPenalty fix (lr * coef): --set pretrain.controller=runs/dagger_mpc_early_small/policy.pt --set anchor.controller=runs/dagger_mpc_early_small/policy.pt --set total_timesteps=1e5 --set anchor.decay_timesteps=2e5 --set eval.freq=5e4 --set checkpoint.freq=5e4 --set select.layouts=16 --set select.runs=8 --set anchor.coef=10 --out runs/ft_anchor10_fixed
# ft_anchor10_fixed ran after commit 'AnchorPenalty: the coefficient scales Adam's step'
# critic warm-up (after the commit adding pretrain.critic_timesteps): --set pretrain.controller=runs/dagger_mpc_early_small/policy.pt --set anchor.controller=runs/dagger_mpc_early_small/policy.pt --set total_timesteps=1e5 --set anchor.decay_timesteps=2e5 --set eval.freq=5e4 --set checkpoint.freq=5e4 --set select.layouts=16 --set select.runs=8 --set pretrain.critic_timesteps=5e4 --out runs/ft_critic_warm
