"""Evaluation: the condition, the top-level `evaluate` loop, the report and gate models, the
bootstrap, the robustness radius, sweep parts, the reference plan and the cost model."""
