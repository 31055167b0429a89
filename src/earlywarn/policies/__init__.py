"""Policy backends behind one interface (:class:`earlywarn.policies.base.Policy`), one folder
each (``minivla/``, ``openvla/``), and the activation capture that hooks any of them
(:mod:`.capture`).

``make_policy(cfg)`` builds the backend named by ``policy.backend`` in the config;
``backend(name)`` is its registered :class:`~earlywarn.policies.base.Backend` (weights,
resources, config rules), cheap to import.
"""
from earlywarn.policies.base import BACKENDS, Backend, Policy, backend, make_policy, register_backend

__all__ = ["BACKENDS", "Backend", "Policy", "backend", "make_policy", "register_backend"]
