"""Rollout traces: the trace contract, declared once and checked (:mod:`.contract`), one shard on
disk (:mod:`.shard`), many read together (:mod:`.traceset`), the resumable writer of the rollout
stage (:mod:`.writer`), and synthetic shards (:mod:`.synthetic`). The contract both halves code
against is ``docs/trace_contract.md`` (its column tables are generated from :mod:`.contract`)."""
