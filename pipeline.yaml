# gaphl pipeline: five cached stages (run with `make reproduce`, inspect with `make status`).
# Runner: src/gaphl/runner/ (entry point python -m gaphl.pipeline). Contract: docs/architecture.md, "Stages and the runner".
#
# params:   one group per stage; each key is a leaf field name of that stage's `Args` dataclass and is
#           passed as `--<key-in-kebab-case> <value>`; a dotted key addresses a config dataclass nested one level
#           in `Args` (`camera.width_px` -> `--camera.width-px`). Values here are the defaults of the `paper` scale
#           unless a profile overrides them. Each stage's author owns its group (targeted edits only).
# stages:   cmd (`python` = the runner's interpreter), deps (files/dirs + upstream `<stage>/<out>`),
#           params (group names or dotted `group.leaf` keys), outs (names under the stage's --out-dir),
#           resumable (optional: the stage continues from a checkpoint dir the runner keeps per cache key).
# profiles: dotted-key overrides; `smoke` = every stage end to end on a CPU (no claim of results), `cpu` =
#           about an hour of real (tiny) training on a 2-core CPU, `gpu` = a quick GPU run, `paper` = the
#           paper's scale. `--profile auto` picks paper on a GPU and smoke otherwise.
# publish_dir: kept by the runner (not passed to the stage, not in its cache key); only `run --publish`
#           (`make reproduce PUBLISH=1`) copies a stage's tables and figures there. Without it nothing under
#           version control is written.

params:
  train:    # stage 01_train_teacher_student (Args in stages/01_train_teacher_student.py; `ppo.*`: gaphl.rl.ppo.PPOConfig,
            # `network.*`: gaphl.rl.networks.NetworkConfig, nested in Args; their defaults there)
    seed: 0
    backend: mjx            # physics: mjx (any JAX device) or native (mujoco.batch on the host CPU; profile cpu_native)
    recipe: paper           # gaphl.rl.recipes: the paper's Table rewards as printed; `walk` profiles: walk_flat_v2
    ppo.num_envs: 4096          # paper: 4096 parallel environments
    methods: [sts, cts, baseline, sts_nogait]   # paper Sec. IV-C: all four
    num_iterations: 8000    # paper: 8000 iterations per method
    ppo.gate_start_iteration: 4000   # paper: teacher-only for the first 4000 iterations ...
    ppo.gate_ramp_iterations: 2000   # ... then lambda rises linearly (ramp length not given in the paper) ...
    ppo.student_ratio_max: 0.5       # ... to 0.5
    ppo.cts_student_ratio: 0.25      # CTS (Wang et al. 2024): fixed student share from iteration 0
    ppo.penalty_scale_start: 0.1     # penalty curriculum (not in the paper): negative terms x0.1 at first ...
    ppo.penalty_ramp_iterations: 2000   # ... rising linearly to the paper's weights (rewards.penalty_curriculum_scale)
    ppo.unroll_length: 24
    ppo.num_epochs: 5                # rsl_rl / IsaacLab: 5 epochs x 4 minibatches (the cpu_native profile: 2 x 2)
    ppo.num_minibatches: 4
    ppo.mirror_loss_weight: 0.1
    network.pri_encoder_hidden: [256, 128]
    network.pro_encoder_hidden: [512, 256]
    network.per_encoder_hidden: [256, 128]
    network.head_hidden: [512, 256, 128]
    network.critic_hidden: [512, 256, 128]
    checkpoint_every: 500
    log_every: 10
  collect:  # stage 02_collect_depth (owner: stage 02 author)
    seed: 0
    backend: mjx            # physics: mjx or native (mujoco.batch; profile cpu_native)
    num_envs: 100           # paper: 100 parallel environments, 10,000 frames at 10 Hz
    num_frames: 10000       # paper: 10,000 frames
    record_every_steps: 5   # 10 Hz at the 50 Hz control rate
    policy_method: sts      # policy folder under stage 01's policies/
    actor: teacher          # teacher (ground-truth heights) or student
    # the depth camera: gaphl.perception.camera.CameraConfig's defaults (Args.camera; override as `camera.width_px: 48`);
    # it travels in the dataset's metadata -> the U-Net folder -> stages 04/05 (the U-Net sees the 25 x 17 map)
  unet:     # stage 03_train_unet (owner: stage 03 author); paper Sec. III-E, Table III
    variants: [ours, only_dice, only_bce, no_edge]   # the loss ablation
    seeds: [0, 1, 2]        # table +- over seeds, paired test of the MAE ordering over seeds x test frames
    features: [16, 32, 64]  # U-Net channels per level (7.2 GFLOP per training step at batch 64, 38 MFLOP a frame)
    lambda_edge: 0.5
    height_edge_weight: 0.0 # L1 weight 1 + this on edge cells (0 = the paper's plain L1; results/paper/reconstruction_settings.md)
    near_edge_width_cells: 1  # error breakdown: near-edge = within this many cells of an edge-target cell
    num_steps: 4000         # step cap: x batch 128 = ~60 epochs of the paper's 8.3k training frames; ~3 ms/step on an H100 (est.)
    plateau_rel_improvement: 0.01   # stopping rule: stop a run when the best val MAE of its last 1000 steps ...
    plateau_window_fraction: 0.25   # ... (a quarter of num_steps) is not 1 % below the best before (0: train to the cap)
    batch_size: 128
    learning_rate: 0.002
    eval_every: 250         # the validation curve in report/curves/ (flattening = converged)
    publish_dir: results/paper   # report, its figures and the latency note -> results/paper/
  eval:     # stage 04_eval_sim (Args in stages/04_eval_sim.py; protocol in gaphl.evaluation.protocol)
    seed: 0
    backend: mjx            # physics: mjx or native (mujoco.batch; profile cpu_native)
    num_rollouts: 256       # per (scenario, method, mode) cell; paper protocol: >= 256
    modes: [height_noisy, unet]   # training-distribution height map, and the full depth -> U-Net loop
    unet_variant: ours
    max_duration_s: 0.0     # 0: each scenario's own duration (12 s)
    distance_scale: 1.0
    trace_duration_s: 24.0
    video_max_cells: 0      # videos of the first success / failure of every (scenario, method) cell
    publish_dir: results/paper
  export:   # stage 05_export_deploy (owner: stage 05 author)
    seed: 0
    method: sts             # the deployable student of this policy folder is exported
    unet_variant: ours      # U-Net folder; only its height head is exported
    parity_rows: 8          # sampled inputs per network for ONNX-vs-JAX parity
    sim_courses: [flat, stairs]   # sim-to-sim courses: flat ground and 15 cm stairs
    sim_duration_s: 10.0
    sim_command_vx_m_s: 0.5
    recorded_ticks: 8       # runtime inputs of the first episode re-checked against JAX

stages:
  01_train_teacher_student:
    desc: S-TS PPO (teacher, student, shared head) plus the baselines -> self-describing policy folders
    cmd: python stages/01_train_teacher_student.py
    deps: [stages/01_train_teacher_student.py, src/gaphl]
    params: [train]
    outs: [policies, curves]
    resumable: true   # --checkpoint-dir/--resume from the runner; `run --max-minutes M` stops it at a checkpoint (exit 75)
  02_collect_depth:
    desc: roll out the trained policy with the under-base depth camera -> depth / height-map MCAP dataset
    cmd: python stages/02_collect_depth.py
    deps: [stages/02_collect_depth.py, src/gaphl, 01_train_teacher_student/policies]
    params: [collect]
    outs: [dataset]
  03_train_unet:
    desc: train the height + edge U-Net on the depth dataset -> self-describing U-Net folders and a report
    cmd: python stages/03_train_unet.py
    deps: [stages/03_train_unet.py, src/gaphl, 02_collect_depth/dataset]
    params: [unet]
    outs: [unet, report]
    resumable: true   # run by run (gaphl.perception.unet_runs): finished (variant, seed) kept per cache key; --max-minutes -> exit 75
  04_eval_sim:
    desc: success rates / terrain levels of every policy in sim, with the ground-truth and U-Net height maps
    cmd: python stages/04_eval_sim.py
    deps: [stages/04_eval_sim.py, src/gaphl, 01_train_teacher_student/policies, 01_train_teacher_student/curves,
           03_train_unet/unet]
    params: [eval]
    outs: [eval]
  05_export_deploy:
    desc: ONNX export of policy + U-Net, deploy.json, checksums, sim-to-sim check of the numpy runtime
    cmd: python stages/05_export_deploy.py
    deps: [stages/05_export_deploy.py, src/gaphl, 01_train_teacher_student/policies, 03_train_unet/unet]
    params: [export]
    outs: [deploy]

profiles:
  smoke:    # ~8 min on a 2-core CPU, ~4 with a warm JAX cache (README, Profiles): every stage end to end, no results
    train.ppo.num_envs: 8
    train.methods: [sts]
    train.num_iterations: 3
    train.ppo.unroll_length: 8
    train.ppo.gate_start_iteration: 1
    train.ppo.gate_ramp_iterations: 1
    train.ppo.penalty_ramp_iterations: 2
    train.checkpoint_every: 3
    train.log_every: 1
    collect.num_envs: 8    # 25 blocks of 5 steps for the 200 frames (2 envs: 100 blocks, 20-28 s in make test)
    collect.backend: native   # stages 02 and 04 on the CPU's fast backend (alone on 2 cores: 57 / 49 s against
    eval.backend: native      # MJX's 122 / 112 s); stage 01 stays on MJX, the training path a GPU runs. The
                              # backend seam is the env's physics step, tested on both (tests/test_native.py);
                              # stages 02 and 04 on MJX: the slow tier and the gpu / paper profiles
    unet.variants: [ours, no_edge]
    unet.seeds: [0]
    unet.features: [8, 16]
    unet.num_steps: 40
    unet.batch_size: 64
    unet.eval_every: 20
    unet.publish_dir: ""
    collect.num_frames: 200
    export.sim_duration_s: 2.0
    eval.num_rollouts: 2
    eval.max_duration_s: 1.0
    eval.distance_scale: 0.1
    eval.trace_duration_s: 1.0
    eval.video_max_cells: 1   # one MP4 + contact sheet proves the video path (about a minute of CPU rendering)
    eval.publish_dir: results/smoke
    export.parity_rows: 2
  gpu:      # a quick run on one GPU (tens of minutes): curves should move, not paper numbers
    train.ppo.num_envs: 4096
    train.methods: [sts]
    train.num_iterations: 400   # ~9.5 min per method on one H200: 179 s compile + 0.96 s/iteration (results/train/gpu_sts.md)
    train.ppo.gate_start_iteration: 200
    train.ppo.gate_ramp_iterations: 100
    train.ppo.penalty_ramp_iterations: 300
    train.checkpoint_every: 50
    # collect: the paper's size (100 envs, 10,000 frames; well under a minute of GPU time)
    unet.seeds: [0]
    unet.num_steps: 2000
    unet.publish_dir: results/gpu
    eval.num_rollouts: 64
    eval.publish_dir: results/gpu
  walk:     # issue #23: the walking recipe on the plane, teacher first (gate by terrain level); a long stage 01 on a
            # time-limited GPU: `python -m gaphl.pipeline run --profile walk --stage 01 --max-minutes 8`, again until
            # it completes (exit 75 = stopped at a checkpoint); stages 02-05 then at the gpu profile's scale
    train.recipe: walk_flat_v2
    train.ppo.num_envs: 4096
    train.methods: [sts]
    train.num_iterations: 20000   # 200 M env steps at 4096 x 24 (the anchors walk within 150-300 M)
    train.ppo.gate_start_iteration: 1000
    train.ppo.gate_ramp_iterations: 300
    train.checkpoint_every: 50
    unet.seeds: [0]
    unet.num_steps: 2000
    unet.publish_dir: results/walk
    eval.num_rollouts: 64
    eval.publish_dir: results/walk
  cpu:      # the best a 2-core CPU does in about an hour: real (tiny) training, every stage at a small scale
    train.ppo.num_envs: 64
    train.methods: [sts]
    train.num_iterations: 200
    train.ppo.gate_start_iteration: 100
    train.ppo.gate_ramp_iterations: 40
    train.ppo.penalty_ramp_iterations: 150
    train.checkpoint_every: 50
    collect.num_envs: 16
    collect.num_frames: 2000
    unet.seeds: [0]
    unet.features: [8, 16]
    unet.num_steps: 600
    unet.batch_size: 64
    unet.eval_every: 200
    unet.publish_dir: results/cpu
    eval.num_rollouts: 16
    eval.publish_dir: results/cpu
  cpu_native:   # issue #31: stage 01 on a 2-core CPU with the native backend (mujoco.batch) and the lean CPU learner;
                # the CPU screen of the walking recipes (scripts/cpu_screen.py) trains every arm with these settings
    train.recipe: walk_flat_v2
    train.backend: native
    train.ppo.num_envs: 64
    train.methods: [sts]
    train.num_iterations: 6511        # 10 M env steps at 64 x 24 (the screen's first mark is 5 M)
    train.ppo.num_epochs: 2           # CPU learner: 2 epochs x 2 minibatches of 768 (default 5 x 4): ...
    train.ppo.num_minibatches: 2      # ... 2,813 env steps/s against 936 with the default learner (results/bench/cpu.md)
    train.ppo.mirror_loss_weight: 0.1 # kept (the default): the symmetry loss stays part of the recipe on every backend
    train.network.pri_encoder_hidden: [128, 64]     # half-width networks (defaults 256 128 / 512 256 / 256 128 /
    train.network.pro_encoder_hidden: [256, 128]    # 512 256 128 / 512 256 128)
    train.network.per_encoder_hidden: [128, 64]
    train.network.head_hidden: [256, 128, 64]
    train.network.critic_hidden: [256, 128, 64]
    train.ppo.gate_start_iteration: 1000
    train.ppo.gate_ramp_iterations: 300
    train.checkpoint_every: 100
    collect.backend: native
    collect.num_envs: 16
    collect.num_frames: 2000
    unet.seeds: [0]
    unet.features: [8, 16]
    unet.num_steps: 600
    unet.batch_size: 64
    unet.eval_every: 200
    unet.publish_dir: ""
    eval.backend: native
    eval.num_rollouts: 16
    eval.publish_dir: ""
  paper:    # the paper's scale (Sec. IV): the values under params are already paper-scale
    train.ppo.num_envs: 4096
    collect.num_envs: 100
