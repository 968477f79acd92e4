"""A toy co-teaching task (noisy-label regression) that shows the runtime serves any task and keeps
runtime tests and fault drills fast."""
