# @package _global_
# a double integrator (position, velocity; acceleration input) under the high-order CBF
# B = h + h' / alpha1, or a braking-distance barrier B = h - w^2 / (2 braking), w the closing
# speed (calm_jax/dynamics/double_integrator.py; docs/robots.md)
dynamics:
  name: double_integrator
  barrier: hocbf       # hocbf | braking
  alpha1: 2.0          # hocbf: psi_1 = h' + alpha1 h [1/s]
  braking: 0.6         # braking: a_b [m/s^2], below every level's accel_ratio * v_max
  accel_ratio: 2.0     # |a_i| <= accel_ratio * v_max [1/s]
  table_speed: 1.6     # the last speed bin's |v| [m/s] (4 equal bins up to it; above: exact bounds)
  velocity_error: 0.05 # the velocity sensor's error bound [m/s]
  velocity_gain: 4.0   # nominal a = velocity_gain * (v_des - v) [1/s]
robot:
  gamma: 2.0           # alpha_2 of the HOCBF (docs/robots.md, "Double integrator": measured)
