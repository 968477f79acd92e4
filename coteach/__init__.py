"""coteach: distributed unsupervised optical flow by co-teaching (CoT-AMFlow).

Packages: ``coteach.runtime`` (task-agnostic co-teaching runtime), ``coteach.tasks.flow`` (the optical-flow
task: AMFlow, occlusion, losses, augmentation), ``coteach.data`` (formats, readers, synthetic data).
"""
__version__ = "0.1.0"
