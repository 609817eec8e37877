# Default workflow profile. Snakemake applies profiles/default/ to every run of this workflow,
# local or cluster (`--workflow-profile none` switches it off; command-line options win).
# So only settings that suit both belong here. In particular no `cores:` -- a workflow profile
# also overrides --profile, and `cores: all` would cap every SLURM job's threads at the cores
# of the submit host. Locally run `snakemake --cores all` (or `make demo`).
printshellcmds: true
show-failed-logs: true
# After a hard kill a job may have written its outputs before Snakemake recorded it finished;
# rerunning such incomplete jobs is what "run the same command again" must do.
rerun-incomplete: true
