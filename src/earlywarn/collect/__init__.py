"""The online half: LIBERO scenes (:mod:`.env`) and their render settings (:mod:`.render`), visual
shifts (:mod:`.shifts`), the world state the label stage's detectors read (:mod:`.progress`:
task progress from LIBERO's goal), action disagreement
(:mod:`.disagreement`), the closed-loop episode (:mod:`.rollout`), environment workers around one
batched policy (:mod:`.vector`), and the rollout job that Snakemake starts (:mod:`.job`)."""
