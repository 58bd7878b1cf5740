"""Layer 3: obstacles, beacons and the workspace (:class:`World`), the builders of the Gap,
Cluttered and random worlds, the route planner and route geometry."""
