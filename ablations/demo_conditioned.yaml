# Paper appendix "Performance on Demo-Conditioned Tasks": the ten Ravens tasks with Transporter
# and CLIPort without language, single-task and multi-task (multi-demo-conditioned). The paper
# reports validation scores for this table. Tasks this simulator does not provide fail with
# "task not available" and show as n/a.
name: demo_conditioned
title: "Demo-conditioned tasks (paper appendix table, validation scores)"
split: val
rows:
  - {label: Transporter, preset: transporter}
  - {label: CLIPort w/o Lang, preset: cliport_nolang}
  - {label: Transporter (multi), preset: transporter, train_task: multi-demo-conditioned,
     train: {steps: 601000}}
  - {label: CLIPort w/o Lang (multi), preset: cliport_nolang, train_task: multi-demo-conditioned,
     train: {steps: 601000}}
tasks:
  - block-insertion
  - place-red-in-green
  - towers-of-hanoi
  - align-box-corner
  - stack-block-pyramid
  - palletizing-boxes
  - assembling-kits
  - packing-boxes
  - manipulating-rope
  - sweeping-piles
demos: [1, 10, 100, 1000]
seeds: [0]
train: {steps: 201000, batch_size: 1}
eval: {val_episodes: 100, test_episodes: 100, workers: 1}
data: {train: 1000, val: 100, test: 100, workers: 4}
scales:
  small:
    rows:
      - {label: Transporter, preset: transporter}
      - {label: CLIPort w/o Lang, preset: cliport_nolang,
         overrides: ["streams.semantic.vision.weights=null"]}
    tasks: [block-insertion, place-red-in-green]
    demos: [1, 2]
    seeds: [0]
    train: {steps: 20, batch_size: 2, save_steps: [10, 20]}
    eval: {val_episodes: 2, test_episodes: 2}
    data: {train: 2, val: 2, test: 2, workers: 1}
    overrides: ["place.n_rotations=12"]
  # A table that learns on a 2-core CPU: the Transporter row with the CPU training recipe
  # (cliport.quickstart.CPU_RECIPE: the two speed switches and the summed loss, not the paper's
  # numerics) on the tasks whose learning curves rise within a few hundred steps (bench/README.md,
  # Learning), 20 val episodes per checkpoint to select, 50 test episodes for the selected one.
  cpu:
    rows:
      - {label: Transporter, preset: transporter}
    tasks: [block-insertion, place-red-in-green, align-box-corner]
    demos: [10]
    seeds: [0]
    train: {steps: 200, batch_size: 1, save_steps: [50, 100, 200]}
    eval: {val_episodes: 20, test_episodes: 50, workers: 2}
    data: {train: 10, val: 20, test: 50, workers: 2}
    overrides: ["place.query_rotation=features", "pick.pad_to_square=false",
                "pick.loss_reduction=sum", "place.loss_reduction=sum"]
