import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

for run in sys.argv[1:]:
    import glob
    for d in sorted(glob.glob(f"{run}/tb/run_*")):
        ea = EventAccumulator(d)
        ea.Reload()
        tags = ea.Tags()["scalars"]
        print(run, d)
        for tag in ("rollout/ep_rew_mean", "train/explained_variance", "train/approx_kl", "train/std", "train/value_loss", "train/clip_fraction"):
            if tag in tags:
                ev = ea.Scalars(tag)
                pick = [*ev[::max(1, len(ev) // 8)], ev[-1]]
                print(f"  {tag}: " + ", ".join(f"{e.step//1000}k:{e.value:.4g}" for e in pick))
