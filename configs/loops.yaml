# Preset: every loop closure, including front-ends' already verified RelativePose loops, passes the rejection
# layers (Mahalanobis gate, PCM, post-update check). Use it with front-ends you do not fully trust, such as
# `msn-frontend sim --outliers R`:  msn-backend serve --config configs/loops.yaml --run-dir runs/sim
loops:
  trust_frontend_loops: false
