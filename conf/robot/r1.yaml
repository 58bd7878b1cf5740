# r1: MR-CBF + local error: eps = eps_hat, global Lipschitz constants
name: r1
gamma: 1.0
gain: 2.0
eps_scale: 1.0
