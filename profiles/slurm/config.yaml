# SLURM profile: snakemake --profile profiles/slurm [--configfile my.yaml]
# Needs snakemake-executor-plugin-slurm (pinned in envs/). Every job is one sbatch job whose
# cpus, memory and time come from the rule's threads and resources (mem_mb, runtime in minutes,
# scaled with the scene's image count and with the attempt number on retries).
executor: slurm
# Jobs queued or running at once. No rule makes per-image jobs, so a scene of N runs needs
# at most ~N + a few jobs in parallel; 100 leaves room for several scenes.
jobs: 100
# Resources of any rule that does not declare its own (all rules here do), and the place for
# your site's account and partition, e.g.:
#   slurm_account: "my_account"
#   slurm_partition: "compute"
default-resources:
  mem_mb: 2000
  runtime: 30
  # slurm_account: "my_account"
  # slurm_partition: "compute"
# Per-rule overrides, e.g. a GPU partition for segmentation, and for the dense rule (which
# already asks for gpu=1, sent as --gpus=1; it runs only where pycolmap has CUDA, see
# docs/meshing.md):
# set-resources:
#   segment:
#     slurm_partition: "gpu"
#     slurm_extra: "'--gres=gpu:1'"
#   dense:
#     slurm_partition: "gpu"
# Outputs are written on the compute nodes; the shared filesystem may show them late.
latency-wait: 60
# A failed job is resubmitted once with twice the memory and time (the rules scale by attempt).
retries: 1
rerun-incomplete: true
printshellcmds: true
show-failed-logs: true
# Let independent runs finish when one fails.
keep-going: true
# Status queries: the plugin uses sacct where accounting (slurmdbd) exists and checks every
# 40 s at first. On a cluster without accounting, use squeue (needs MinJobAge >= 300 there):
# slurm-status-command: squeue
slurm-init-seconds-before-status-checks: 40
max-status-checks-per-second: 1
# Conda deployment on the nodes (envs/semval.yaml), see README:
# software-deployment-method: conda
