"""harvest_core: the science of harvest (scenarios, channel, batched simulator, policies,
perturbations, evaluation, training). It knows nothing of HTTP, SQL or queues."""

__version__ = "0.1.0"
