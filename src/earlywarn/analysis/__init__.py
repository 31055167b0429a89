"""The offline half: failure events and τ from the traces' world state (:mod:`.detectors`) and the
label audit (:mod:`.audit`), step labels around τ, episode splits per protocol, monitors (one registry,
:data:`earlywarn.analysis.monitors.MONITORS`), scores and AUROC/AUPRC, episode-bootstrap
intervals, the warning controller and its replay, and summaries of online-response rollouts.
Nothing here imports the rollout, policy or training code."""
