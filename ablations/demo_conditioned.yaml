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
# The paper's reported score of every cell the table defines (row label -> task -> one value
# per count in paper.demos), printed beside ours. Paper appendix table "Performance on Demo-Conditioned Tasks" (validation scores,
# 100 episodes).
paper:
  demos: [1, 10, 100, 1000]
  scores:
    Transporter:
      block-insertion: [97, 100, 100, 100]
      place-red-in-green: [100, 100, 100, 100]
      towers-of-hanoi: [52.3, 90.3, 98.7, 100]
      align-box-corner: [69, 85, 100, 97]
      stack-block-pyramid: [51.7, 74.8, 96.8, 99.3]
      palletizing-boxes: [91.6, 99, 99.9, 99.9]
      assembling-kits: [33.2, 67.4, 98.2, 100]
      packing-boxes: [88.6, 96, 98.2, 100]
      manipulating-rope: [62.7, 78.5, 93.7, 97.8]
      sweeping-piles: [98.8, 100, 99.9, 99.8]
    "CLIPort w/o Lang":
      block-insertion: [100, 100, 100, 100]
      place-red-in-green: [100, 100, 100, 100]
      towers-of-hanoi: [88.7, 99, 99.7, 100]
      align-box-corner: [59, 98, 99, 99]
      stack-block-pyramid: [71, 92, 95.3, 97.8]
      palletizing-boxes: [89.4, 98.6, 99.6, 99.4]
      assembling-kits: [52.8, 83.2, 92.8, 97.8]
      packing-boxes: [96.9, 99.5, 100, 100]
      manipulating-rope: [69.4, 93.6, 97.9, 100]
      sweeping-piles: [99.2, 100, 100, 100]
    "Transporter (multi)":
      block-insertion: [98, 99, 100, 100]
      place-red-in-green: [91.5, 99.5, 100, 100]
      towers-of-hanoi: [49.6, 79.6, 96.3, 92.9]
      align-box-corner: [50, 99, 99, 100]
      stack-block-pyramid: [16.3, 37.3, 36, 26.7]
      palletizing-boxes: [90.7, 98.7, 99.7, 99.1]
      assembling-kits: [22.6, 58.6, 66.8, 68.8]
      packing-boxes: [93.4, 96.6, 100, 100]
      manipulating-rope: [34.3, 68.7, 87.2, 83.7]
      sweeping-piles: [92.5, 97, 95.6, 97.3]
    "CLIPort w/o Lang (multi)":
      block-insertion: [0, 99, 100, 100]
      place-red-in-green: [0, 94.7, 100, 92.5]
      towers-of-hanoi: [0, 57.6, 85.9, 75.3]
      align-box-corner: [0, 86, 98, 100]
      stack-block-pyramid: [0, 66, 80.8, 77.7]
      palletizing-boxes: [0, 61.1, 94.9, 86.4]
      assembling-kits: [0, 86.6, 95.2, 89]
      packing-boxes: [0.4, 98.8, 99.3, 100]
      manipulating-rope: [0.4, 90, 85.2, 93.2]
      sweeping-piles: [6.5, 99.8, 100, 100]
scales:
  # Proves the pipeline end to end in about an hour on a CPU: 20 training steps are far too few to
  # learn, so scores near 0 are expected. (`small` is an alias of this scale.)
  smoke:
    description: >-
      smoke test of the pipeline (20 training steps, 2 episodes per split, 12 place rotations,
      random-init CLIP): scores near 0 are expected, and no cell says anything about the method.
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
  # A table that learns on a 2-core CPU in at most 2.5 hours (bench/README.md, "The cpu table"):
  # the Transporter row with the CPU training recipe on the tasks whose measured learning curves
  # rise within 200 steps and whose episodes are short (1-3 actions), 20 val episodes per
  # checkpoint to select one and 50 test episodes to score it. It reports test scores (the
  # selected checkpoint's val score is biased upwards by the selection); the paper's are val.
  # Only the 10-demo column fits the 2.5 hours: a 1-demo column costs as much again (the same
  # steps and episodes), so it is left out.
  cpu:
    description: >-
      a table that learns on a 2-core CPU: the Transporter with the CPU recipe, 200 steps, on the
      tasks a CPU learns within them (chosen from measured learning curves); test scores of the
      checkpoint selected on val, beside the paper's validation scores after 201K steps.
    split: test
    recipe: cpu
    rows:
      - {label: Transporter, preset: transporter}
    tasks: [block-insertion, place-red-in-green, align-box-corner]
    demos: [10]
    seeds: [0]
    train: {steps: 200, batch_size: 1, save_steps: [50, 100, 200]}
    eval: {val_episodes: 20, test_episodes: 50, workers: 2}
    data: {train: 10, val: 20, test: 50, workers: 2}
  # About a day on one GPU (not measured here: no GPU was available to time it). Both rows on all
  # ten tasks at 1, 10 and 100 demos with the paper's numerics, 20K steps a cell (a tenth of the
  # paper's), 50 val episodes per checkpoint and 100 test episodes.
  gpu:
    description: >-
      about a day on one GPU (an estimate, not measured): both rows, all ten tasks, 1/10/100
      demos, 20K steps with the paper's numerics, 50 val episodes per checkpoint, 100 test episodes.
    rows:
      - {label: Transporter, preset: transporter}
      - {label: CLIPort w/o Lang, preset: cliport_nolang}
    demos: [1, 10, 100]
    train: {steps: 20000, batch_size: 1, save_steps: [2000, 5000, 10000, 20000]}
    eval: {val_episodes: 50, test_episodes: 100, workers: 4}
    data: {train: 100, val: 50, test: 100, workers: 4}
