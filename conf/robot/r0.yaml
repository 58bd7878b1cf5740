# r0: MR-CBF baseline: eps = eps_max, global Lipschitz constants
name: r0
gamma: 1.0
gain: 2.0
eps_scale: 1.0
