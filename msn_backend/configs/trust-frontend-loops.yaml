# Preset (opt-in): front-ends' already verified RelativePose loops skip every rejection layer and enter the graph
# with the robust kernel only. Only for a front-end whose loops you trust completely; by default every loop,
# whoever sent it, passes the Mahalanobis gate, PCM, the post-update check and the consistency check.
#   msn-backend serve --config configs/trust-frontend-loops.yaml --run-dir runs/trusted
loops:
  trust_frontend_loops: true
