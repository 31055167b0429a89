"""Paper outputs: LaTeX helpers (:mod:`.latex`), the tables (:mod:`.tables`), the layer figure
(:mod:`.figures`) and the registry that says how each output is built (:mod:`.registry`).
Reads only the offline half's intermediate tables; never the rollout, policy or training code."""
