# no objective: a job returns its metrics dict (metrics.json, summary.csv as always)
metrics: []
