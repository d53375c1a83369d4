"""Scenario sources, diagram assembly and the ``run(scenario)`` entry point."""
