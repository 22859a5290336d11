"""Planner service package: action samplers (samplers.py), the planner plugin registry (planners.py), the
target shape library (targets.py) and the "planner" service (service.py)."""
