#!/bin/bash
# fine-tuning runs (issue 28 item 1): the shipped config and the plan-residual variant, 3e5 timesteps each
cd /work/wt28 && export PYTHONPATH=$PWD
SET="--set pretrain.controller=runs/dagger_mpc_early_small/policy.pt --set anchor.controller=runs/dagger_mpc_early_small/policy.pt --set total_timesteps=2e5 --set anchor.decay_timesteps=2e5 --set eval.freq=1e5 --set checkpoint.freq=1e5 --set select.layouts=16 --set select.runs=8"
nohup /work/main/.venv/bin/python -m train.cli train --config ppo_finetune_student_small $SET --out runs/ft_student > logs/ft_student.log 2>&1 &
nohup /work/main/.venv/bin/python -m train.cli train --config ppo_finetune_student_plan_small $SET --out runs/ft_student_plan > logs/ft_student_plan.log 2>&1 &
