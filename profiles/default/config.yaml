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
# Reruns follow changed params, newer inputs, environments and rule code, but not a changed set
# of input files: the features job's chunk files change with features.chunk_size while its
# database does not. A rule's params name what its stage reads, and the rules that gather many
# runs' files list them as a param (workflow/rules/common.smk, input_set).
rerun-triggers: [mtime, params, software-env, code]
