"""Deployment: ONNX export, the deploy bundle (deploy.json + checksums), a numpy+onnxruntime runtime,
sim-to-sim.

Modules (import them directly; this package imports nothing so that the runtime stays JAX-free):

- ``gaphl.deploy.bundle``  ``DeployConfig`` (the deploy.json schema), sha256 checksums, bundle validation. No
                           JAX.
- ``gaphl.deploy.export``  jax2onnx export of the student policy and the U-Net height head, fp16 variant,
  ONNX metadata, ``build_trt.sh``. Imports JAX.
- ``gaphl.deploy.runtime`` the 50 Hz reference runtime (numpy + onnxruntime). No JAX.
- ``gaphl.deploy.native_loop`` the one native-MuJoCo control loop (the runtime driving an MjModel with a CPU
  ray-cast depth camera, PD at every physics step, the fall check), shared by sim2sim and the play viewer. No
  JAX.
- ``gaphl.deploy.sim2sim`` the runtime against native MuJoCo on the flat and stairs courses (``native_loop``).
  No JAX in the loop.

Observation normalization lives *inside* the policy ONNX graph (the running mean/std of the training
normalizer are baked in as constants), so the runtime and the robot feed raw observations.
"""
