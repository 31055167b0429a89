"""Training the embedded mini-VLA: a scripted privileged-state LIBERO expert (:mod:`.expert`),
its demonstrations (:mod:`.demos`), and behaviour cloning with optional DAgger (:mod:`.train`)."""
