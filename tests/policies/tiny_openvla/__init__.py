"""A tiny OpenVLA-shaped checkpoint for the ``openvla`` backend's tests (see ``build.py``)."""
