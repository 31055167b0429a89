# Default Snakemake profile for earlywarn (a 2-core laptop/CI machine). Plain `snakemake` from the
# repository root uses it: Snakemake reads the workflow profile profiles/default next to the
# Snakefile, and profiles/ links to workflow/profiles/.
cores: 2
printshellcmds: true
rerun-incomplete: true
keep-going: false
latency-wait: 5
