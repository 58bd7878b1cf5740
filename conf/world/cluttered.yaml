# Cluttered world: a bent route through a dense field of circles (paper Fig. 9b).
name: cluttered
cell: 0.5
n_pairs: 64
certified: true
table_seed: 0
