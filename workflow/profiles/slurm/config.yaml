# Snakemake profile for a Slurm cluster: `make study PROFILE=slurm` (README, "On a cluster").
# Snakemake runs on the submit host and sends every job but the paper outputs (a localrule) to
# Slurm through snakemake-executor-plugin-slurm (pinned in pyproject.toml). Each job re-reads the
# workflow (7-15 s), so light rules are grouped into one job each (see `groups`). The working
# directory must be on a file system the compute nodes share.
executor: slurm
jobs: 100                      # Slurm jobs queued or running at once
cores: 2                       # for the local rule (paper) on the submit host
latency-wait: 60               # seconds to wait for outputs to appear on a shared file system
printshellcmds: true
rerun-incomplete: true
keep-going: false

# Job status through squeue: works on clusters without an accounting database (slurmdbd), where
# the plugin's default, sacct, fails and Snakemake would wait forever without a message. Needs
# Slurm's MinJobAge >= 3 x the interval below (default MinJobAge is 300 s; the plugin falls back to
# sacct otherwise). On a cluster with accounting, `slurm-status-command: sacct` also works.
slurm-status-command: squeue
slurm-init-seconds-before-status-checks: 20
slurm-keep-successful-logs: true  # .snakemake/slurm_logs/rule_<rule>/<wildcards>/<jobid>.log

# Every rule declares threads, mem_mb and runtime (minutes) in workflow/rules/*.smk, and the rollout
# rule `gpu` from the policy backend (minivla: 0; openvla: 1, sent to sbatch as --gpus=1). These
# apply only to a rule that declares none. A cluster that needs an account or a partition:
#   default-resources: [slurm_account=myproject, slurm_partition=cpu, mem_mb=2000, runtime=30]
#   set-resources: {rollout: {slurm_partition: gpu}}     # GPU nodes in a partition of their own
default-resources:
  mem_mb: 2000
  runtime: 30

# Light rules share a job (connected jobs of one group run in DAG order inside one allocation):
# each stage's cluster group is in its row of the stage table (earlywarn.pipeline.STAGES: events,
# labels and splits are group "prepare"; a protocol's fit, score, metrics, bootstrap, warnings,
# conformal ... group "protocol"; online, which reads the live shards, stands alone), which the
# rules carry (`group:`), so nothing is listed here.
