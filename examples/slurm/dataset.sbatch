#!/bin/bash
# A funcbin dataset as a Slurm array job: array task K of N makes the scenes i with
# i % N == K (funcbin reads K and N from SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT),
# every task into the same OUT; the task that finds every scene there writes dataset.json
# and annotations/. Scene i depends only on (seed, i): the bytes equal a one-machine run.
#
# Submit (from a shell where `funcbin` runs, e.g. after `source .venv/bin/activate`;
# sbatch passes that environment on):
#   mkdir -p logs
#   export CONFIG=configs/datasets/paper.yaml OUT=/shared/datasets/paper
#   sbatch examples/slurm/dataset.sbatch          (prints: Submitted batch job JOBID)
# Check:
#   squeue -j JOBID  /  sacct -j JOBID --format=JobID,State,Elapsed   (one line per task)
#   ls "$OUT"/dataset.json "$OUT"/annotations/   (there once the last task finished)
#   funcbin dataset audit "$OUT"
# A task failed: submit the same array again (same --array, same OUT). --resume keeps every
# finished scene, so the shards that were done end at once and the rest make what is missing.
# (Not `--array=3` alone: that is a one-task array, shard 0/1, i.e. every missing scene.)
#
# OUT must be on a filesystem every node sees at the same path, with working file locks
# (flock: NFSv4, CephFS, GPFS; Lustre mounted with -o flock). Keep --array contiguous from 0
# (K is SLURM_ARRAY_TASK_ID - SLURM_ARRAY_TASK_MIN, N the task count). A "%4" suffix
# (at most 4 at once) is fine.
#SBATCH --job-name=funcbin-dataset
#SBATCH --array=0-7
#SBATCH --cpus-per-task=2
#SBATCH --mem-per-cpu=2G
#SBATCH --time=02:00:00
#SBATCH --output=logs/dataset-%A_%a.log
#SBATCH --requeue
set -euo pipefail

CONFIG=${CONFIG:-configs/datasets/default.yaml}
OUT=${OUT:?set OUT to a folder on the shared filesystem}
WORKERS=${SLURM_CPUS_PER_TASK:-1}  # a process pool inside each task, one worker a CPU

# --resume: a requeued or resubmitted task keeps its finished scenes instead of being refused
funcbin dataset --config "$CONFIG" --out "$OUT" --workers "$WORKERS" --resume --no-progress
