horizon: 60.0
dt: 0.02
working_set: 4
deadlock_time: 5.0
deadlock_progress: 0.25
goal_tolerance: 0.25
record: false
