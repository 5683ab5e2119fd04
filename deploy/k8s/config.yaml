# What every dat-runtime process of the run shares: the config overrides and the router.
# All processes must use the same config (here the embedded paper example plus DAT_SET; mount a
# TOML file and set DAT_CONFIG for another one).
apiVersion: v1
kind: ConfigMap
metadata:
  name: dat-run
  labels:
    app.kubernetes.io/name: dat-runtime
data:
  DAT_SET: '["run.steps=5000", "run.seed=0"]'
  DAT_ZENOH_MODE: client
  DAT_CONNECT: tcp/dat-router:7447
