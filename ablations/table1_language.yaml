# Paper Table 1: language-conditioned test results. Methods as rows; every task at 1, 10, 100
# and 1000 training demonstrations as columns; 100 val episodes pick the checkpoint, 100 test
# episodes give the score. Single-task models train 201K iterations, multi-task models 601K.
name: table1_language
title: "Language-conditioned test results (paper Table 1)"
split: test
rows:
  - {label: Transporter-only, preset: transporter}
  - {label: CLIP-only, preset: clip_only}
  - {label: RN50-BERT, preset: rn50_bert}
  - {label: CLIPort (single), preset: cliport}
  - label: CLIPort (multi)
    preset: cliport
    train_task: multi-language-conditioned
    train: {steps: 601000}
  - label: CLIPort (multi-attr)
    preset: cliport
    train_task: "multi-attr-{task}"
    train: {steps: 601000}
    tasks: [packing-boxes-pairs-unseen-colors, packing-unseen-google-objects-seq,
            packing-unseen-google-objects-group, stack-block-pyramid-seq-unseen-colors,
            separating-piles-unseen-colors, towers-of-hanoi-seq-unseen-colors,
            assembling-kits-seq-unseen-colors, put-block-in-bowl-unseen-colors]
tasks:
  - packing-boxes-pairs-seen-colors
  - packing-boxes-pairs-unseen-colors
  - packing-seen-google-objects-seq
  - packing-unseen-google-objects-seq
  - packing-seen-google-objects-group
  - packing-unseen-google-objects-group
  - stack-block-pyramid-seq-seen-colors
  - stack-block-pyramid-seq-unseen-colors
  - separating-piles-seen-colors
  - separating-piles-unseen-colors
  - towers-of-hanoi-seq-seen-colors
  - towers-of-hanoi-seq-unseen-colors
  - align-rope
  - packing-shapes
  - assembling-kits-seq-seen-colors
  - assembling-kits-seq-unseen-colors
  - put-block-in-bowl-seen-colors
  - put-block-in-bowl-unseen-colors
demos: [1, 10, 100, 1000]
seeds: [0]
train: {steps: 201000, batch_size: 1}
eval: {val_episodes: 100, test_episodes: 100, workers: 1}
data: {train: 1000, val: 100, test: 100, workers: 4}
scales:
  # Finishes on a CPU: two tasks, the single-task rows, random-init encoders (nothing to
  # download), 12 place rotations, a few demos, steps and episodes. Numbers are not the paper's.
  small:
    rows:
      - {label: Transporter-only, preset: transporter}
      - {label: CLIP-only, preset: clip_only,
         overrides: ["streams.net.vision.weights=null", "streams.net.text.weights=null"]}
      - {label: CLIPort (single), preset: cliport,
         overrides: ["streams.semantic.vision.weights=null", "streams.semantic.text.weights=null"]}
    tasks: [put-block-in-bowl-seen-colors, put-block-in-bowl-unseen-colors]
    demos: [1, 3]
    seeds: [0]
    train: {steps: 20, batch_size: 2, save_steps: [10, 20]}
    eval: {val_episodes: 2, test_episodes: 2}
    data: {train: 3, val: 2, test: 2, workers: 1}
    overrides: ["place.n_rotations=12"]
