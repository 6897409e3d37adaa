"""The scenario files, shipped in the package as `shaping.diagrams` (see
`shaping.scenarios.scenario_path`)."""
