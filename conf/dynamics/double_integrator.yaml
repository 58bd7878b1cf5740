# a double integrator (position, velocity; acceleration input) under the high-order CBF
# B = h + h' / alpha1 (calm_jax/dynamics/double_integrator.py)
name: double_integrator
alpha1: 2.0          # psi_1 = h' + alpha1 h [1/s]
accel_ratio: 2.0     # |a_i| <= accel_ratio * v_max [1/s]
velocity_bound: 1.0  # |v_i| <= velocity_bound: the box the Lipschitz constants cover [m/s]
velocity_error: 0.05 # the velocity sensor's error bound [m/s]
velocity_gain: 4.0   # nominal a = velocity_gain * (v_des - v) [1/s]
