# a unicycle (x, y, heading; inputs v and w = lookahead * omega): the nominal controller steers
# a look-ahead point, and the barrier acts on it or on the body (calm_jax/dynamics/unicycle.py)
name: unicycle
barrier: lookahead   # lookahead (B at the look-ahead point, radius + l) | body (B = h(p))
lookahead: 0.01      # l [m]: the look-ahead point's distance ahead of the axle
v_min_ratio: -0.5    # v in [v_min_ratio * v_max, v_max] (0: no reversing)
turn_ratio: 30.0     # |omega| <= turn_ratio * v_max [rad/m]
heading_error: 0.05  # the heading sensor's error bound [rad]
