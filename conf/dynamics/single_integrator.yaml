# the paper's holonomic single integrator p' = u (calm_jax/dynamics/single_integrator.py)
name: single_integrator
