"""The ``coteach`` command: launch, worker, coordinator, eval, infer, export, plot."""
