# @package hydra.callbacks
# hydra/callbacks=mlflow: log every job (config, metrics, files) to MLflow
# (calm_jax/io/tracking.py; pip install 'calm-jax[mlflow]')
mlflow:
  _target_: calm_jax.io.tracking.MLflowCallback
  tracking_uri: null   # null: MLflow's default, ./mlruns (its local store, no server)
  experiment: calm-jax
