# a unicycle (x, y, heading; inputs v and w = lookahead * omega) whose barriers act on a
# look-ahead point (calm_jax/dynamics/unicycle.py)
name: unicycle
lookahead: 0.1       # l [m]: barrier radii grow by l, so the body is clear when the point is
v_min_ratio: -0.5    # v in [v_min_ratio * v_max, v_max] (0: no reversing)
turn_ratio: 10.0     # |omega| <= turn_ratio * v_max [rad/m]
heading_error: 0.05  # the heading sensor's error bound [rad]
