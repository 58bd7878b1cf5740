# Gap world: six openings 2.50 ... 1.75 m wide along y = 0 (paper Fig. 9a).
name: gap
obstacle_radius: 1.0
spacing: 4.0
cell: 0.5
n_pairs: 64
certified: true
table_seed: 0
