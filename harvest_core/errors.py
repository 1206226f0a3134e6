"""Errors the core raises for bad input. Each carries one line a person can act on, so the
CLI prints it as is (exit 2) and the service maps it to a 4xx problem+json."""


class HarvestError(Exception):
    """Base of every error harvest_core raises on purpose."""


class ScenarioError(HarvestError):
    """A scenario is malformed or invalid (the message names the field)."""


class BundleError(HarvestError):
    """A policy file is not a valid harvest safetensors bundle."""


class EvaluationError(HarvestError):
    """An evaluation request cannot be run as asked."""


class BudgetViolation(EvaluationError):
    """An attack produced a perturbation larger than its epsilon (SPEC §6)."""


class EvaluationCancelled(HarvestError):
    """The caller asked an evaluation in progress to stop."""
