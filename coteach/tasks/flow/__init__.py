"""The optical-flow task: AMFlow (model, ops), inference, and the flow-specific parts of training."""
