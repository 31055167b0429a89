"""The online half: LIBERO scenes (:mod:`.env`), visual shifts (:mod:`.shifts`), failure
detectors (:mod:`.detectors`), action disagreement (:mod:`.disagreement`), the closed-loop
episode and shard (:mod:`.rollout`) and the rollout job that Snakemake starts (:mod:`.job`)."""
