"""The online half: LIBERO scenes (:mod:`.env`) and their render settings (:mod:`.render`), visual
shifts (:mod:`.shifts`), failure detectors (:mod:`.detectors`), action disagreement
(:mod:`.disagreement`), the closed-loop episode (:mod:`.rollout`), environment workers around one
batched policy (:mod:`.vector`), and the rollout job that Snakemake starts (:mod:`.job`)."""
