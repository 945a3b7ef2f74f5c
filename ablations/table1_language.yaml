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
# The paper's reported score of every cell the table defines (row label -> task -> one value
# per count in paper.demos), printed beside ours. Paper Table 1 (test scores, 100 episodes). CLIPort (multi-attr) has scores only
# on the unseen variants it was held out on; the paper prints '–' elsewhere.
paper:
  demos: [1, 10, 100, 1000]
  scores:
    Transporter-only:
      packing-boxes-pairs-seen-colors: [44.2, 55.2, 54.2, 52.4]
      packing-boxes-pairs-unseen-colors: [34.6, 48.7, 47.2, 54.1]
      packing-seen-google-objects-seq: [26.2, 39.7, 45.4, 46.3]
      packing-unseen-google-objects-seq: [19.9, 29.8, 28.7, 37.3]
      packing-seen-google-objects-group: [60, 54.3, 61.5, 59.9]
      packing-unseen-google-objects-group: [46.2, 54.7, 49.8, 52]
      stack-block-pyramid-seq-seen-colors: [4.5, 2.3, 5.2, 4.5]
      stack-block-pyramid-seq-unseen-colors: [3, 4, 2.3, 5.8]
      separating-piles-seen-colors: [42.7, 52.3, 42, 48.4]
      separating-piles-unseen-colors: [41.2, 49.2, 44.7, 52.3]
      towers-of-hanoi-seq-seen-colors: [25.4, 67.9, 98, 99.9]
      towers-of-hanoi-seq-unseen-colors: [24.3, 44.6, 71.7, 80.7]
      align-rope: [6.9, 30.6, 33.1, 51.5]
      packing-shapes: [16, 20, 22, 22]
      assembling-kits-seq-seen-colors: [5.8, 11.6, 28.6, 29.6]
      assembling-kits-seq-unseen-colors: [7.8, 17.6, 25.6, 28.4]
      put-block-in-bowl-seen-colors: [16.8, 33.3, 62.7, 64.7]
      put-block-in-bowl-unseen-colors: [11.7, 17.2, 14.8, 18.7]
    CLIP-only:
      packing-boxes-pairs-seen-colors: [38.6, 69.7, 88.5, 87.1]
      packing-boxes-pairs-unseen-colors: [33, 65.5, 68.8, 61.2]
      packing-seen-google-objects-seq: [29.1, 67.9, 89.3, 95.8]
      packing-unseen-google-objects-seq: [37.1, 49.4, 60.4, 57.8]
      packing-seen-google-objects-group: [52.5, 62, 89.6, 92.7]
      packing-unseen-google-objects-group: [43.4, 65.9, 73.1, 70]
      stack-block-pyramid-seq-seen-colors: [6.3, 28.7, 55.7, 54.8]
      stack-block-pyramid-seq-unseen-colors: [2, 12.2, 18.3, 19.5]
      separating-piles-seen-colors: [43.5, 55, 84.9, 90.2]
      separating-piles-unseen-colors: [59.9, 49.6, 73, 71]
      towers-of-hanoi-seq-seen-colors: [9.4, 52.6, 88.6, 45.3]
      towers-of-hanoi-seq-unseen-colors: [24.7, 47, 67, 58]
      align-rope: [13.4, 48.7, 70.4, 70.7]
      packing-shapes: [13, 28, 44, 50]
      assembling-kits-seq-seen-colors: [0.8, 9.2, 19.8, 23]
      assembling-kits-seq-unseen-colors: [2, 4.6, 10.8, 19.8]
      put-block-in-bowl-seen-colors: [23.5, 60.2, 93.5, 97.7]
      put-block-in-bowl-unseen-colors: [11.2, 34.2, 33.2, 44.5]
    RN50-BERT:
      packing-boxes-pairs-seen-colors: [36.2, 64, 94.7, 90.3]
      packing-boxes-pairs-unseen-colors: [31.4, 52.7, 65.6, 72.1]
      packing-seen-google-objects-seq: [32.9, 48.4, 87.9, 94]
      packing-unseen-google-objects-seq: [29.3, 48.5, 48.3, 56.1]
      packing-seen-google-objects-group: [46.4, 52.9, 76.5, 86.4]
      packing-unseen-google-objects-group: [43.2, 52, 66.3, 73.7]
      stack-block-pyramid-seq-seen-colors: [5.3, 35, 89, 97.5]
      stack-block-pyramid-seq-unseen-colors: [6.2, 12.2, 21.5, 30.7]
      separating-piles-seen-colors: [31.8, 47.8, 46.5, 46.5]
      separating-piles-unseen-colors: [33.4, 44.4, 41.3, 44.9]
      towers-of-hanoi-seq-seen-colors: [28, 66.1, 91.3, 92.1]
      towers-of-hanoi-seq-unseen-colors: [17.4, 75.1, 85.3, 89.3]
      align-rope: [3.1, 25, 63.8, 57.1]
      packing-shapes: [19, 25, 32, 44]
      assembling-kits-seq-seen-colors: [2.2, 5.6, 11.6, 21.8]
      assembling-kits-seq-unseen-colors: [1.6, 6.4, 10.4, 18.4]
      put-block-in-bowl-seen-colors: [13.8, 44.5, 81.2, 91.8]
      put-block-in-bowl-unseen-colors: [16.2, 23, 30.3, 23.8]
    "CLIPort (single)":
      packing-boxes-pairs-seen-colors: [51.6, 82.9, 92.7, 98.2]
      packing-boxes-pairs-unseen-colors: [45.6, 65.3, 68.6, 71.5]
      packing-seen-google-objects-seq: [14.8, 59.5, 86.8, 96.2]
      packing-unseen-google-objects-seq: [27.2, 50, 65.5, 71.9]
      packing-seen-google-objects-group: [52.7, 67, 84.1, 94]
      packing-unseen-google-objects-group: [61.5, 66.2, 78.4, 81.5]
      stack-block-pyramid-seq-seen-colors: [28.3, 64.7, 93.3, 98.8]
      stack-block-pyramid-seq-unseen-colors: [13.7, 24.3, 31.2, 41.3]
      separating-piles-seen-colors: [54.5, 59.5, 93.1, 98]
      separating-piles-unseen-colors: [47.2, 51, 76.6, 75.2]
      towers-of-hanoi-seq-seen-colors: [59.4, 92.9, 97.4, 100]
      towers-of-hanoi-seq-unseen-colors: [56.1, 89.7, 95.9, 99.4]
      align-rope: [20.1, 77.4, 85.6, 95.4]
      packing-shapes: [21, 26, 40, 37]
      assembling-kits-seq-seen-colors: [12.2, 17.8, 47, 66.6]
      assembling-kits-seq-unseen-colors: [16.2, 18, 35.4, 34.8]
      put-block-in-bowl-seen-colors: [23.5, 68.3, 92.5, 100]
      put-block-in-bowl-unseen-colors: [18, 35.3, 37.3, 25]
    "CLIPort (multi)":
      packing-boxes-pairs-seen-colors: [66.8, 88.6, 94.1, 96.6]
      packing-boxes-pairs-unseen-colors: [59, 69.7, 76.2, 71.4]
      packing-seen-google-objects-seq: [41.6, 78.4, 85, 84.4]
      packing-unseen-google-objects-seq: [40.7, 51.1, 65.8, 70.3]
      packing-seen-google-objects-group: [71.3, 84.6, 89.6, 88.3]
      packing-unseen-google-objects-group: [68.4, 69.6, 78.4, 80.3]
      stack-block-pyramid-seq-seen-colors: [33.5, 75.3, 96.8, 96.5]
      stack-block-pyramid-seq-unseen-colors: [23.3, 26.8, 31.7, 22.2]
      separating-piles-seen-colors: [48.9, 72.4, 90.3, 89]
      separating-piles-unseen-colors: [56.6, 62.6, 64.9, 62.8]
      towers-of-hanoi-seq-seen-colors: [61.6, 96.3, 98.7, 98.1]
      towers-of-hanoi-seq-unseen-colors: [60.1, 65.6, 76.7, 68.7]
      align-rope: [19.6, 49.3, 82.4, 74.9]
      packing-shapes: [25, 35, 37, 31]
      assembling-kits-seq-seen-colors: [11.4, 34.8, 46.2, 52.4]
      assembling-kits-seq-unseen-colors: [7.8, 21.6, 29, 25.4]
      put-block-in-bowl-seen-colors: [54, 90.2, 99.5, 100]
      put-block-in-bowl-unseen-colors: [32, 48.8, 55.3, 45.8]
    "CLIPort (multi-attr)":
      packing-boxes-pairs-unseen-colors: [46.2, 72, 86.2, 80.3]
      packing-unseen-google-objects-seq: [35.4, 45.1, 78.9, 87.4]
      packing-unseen-google-objects-group: [48.6, 69.3, 84.8, 89.1]
      stack-block-pyramid-seq-unseen-colors: [15.5, 51.5, 59.3, 79.8]
      separating-piles-unseen-colors: [49.9, 51.8, 48.2, 59.8]
      towers-of-hanoi-seq-unseen-colors: [56.7, 78, 88.3, 96.9]
      assembling-kits-seq-unseen-colors: [7.6, 10.4, 43.8, 34.6]
      put-block-in-bowl-unseen-colors: [23, 41.8, 66.5, 75.7]
scales:
  # Finishes on a CPU: two tasks, the single-task rows, random-init encoders (nothing to
  # download), 12 place rotations, a few demos, steps and episodes. Numbers are not the paper's.
  smoke:
    description: >-
      smoke test of the pipeline (20 training steps, 2 episodes per split, 12 place rotations, random-init encoders): scores near 0 are expected, and no cell says anything about the method.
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
  # Language tasks on a 2-core CPU: the Transporter-only row (which cannot ground colours, so its
  # ceiling on put-block-in-bowl is about 50 %) and CLIPort, each trained once on the seen-colors
  # train split (the unseen variant's train split holds the same colours) and tested on both
  # variants. CLIPort uses the pretrained CLIP where it can be loaded (cached, or downloadable);
  # offline it falls back to random-init frozen encoders and the header says so. Measured on an
  # AVX2-only 2-core CPU (bench/README.md, "The cpu Table 1"): training 200 steps took 45 min for
  # the Transporter beside another job and 51 min for CLIPort (12 s a step alone); scoring a
  # checkpoint on 20 val episodes took 4-7 min, on 50 test episodes about 8 min.
  cpu:
    description: >-
      language tasks on a 2-core CPU: Transporter-only and CLIPort with the CPU recipe, 200 steps
      from 10 demos on the seen-colors train split, tested on the seen and unseen variants; with
      random-init encoders (offline) the CLIPort row tests the architecture, not CLIP's semantics.
    recipe: cpu
    rows:
      - {label: Transporter-only, preset: transporter, train_task: put-block-in-bowl-seen-colors}
      - {label: CLIPort (single), preset: cliport, train_task: put-block-in-bowl-seen-colors,
         if_no_pretrained: ["streams.semantic.vision.weights=null", "streams.semantic.text.weights=null"]}
    tasks: [put-block-in-bowl-seen-colors, put-block-in-bowl-unseen-colors]
    demos: [10]
    seeds: [0]
    train: {steps: 200, batch_size: 1, save_steps: [100, 200]}
    eval: {val_episodes: 20, test_episodes: 50, workers: 2}
    data: {train: 10, val: 20, test: 50, workers: 2}
  # About a day on one GPU (an estimate: no GPU was available to time it): Transporter-only and
  # CLIPort with pretrained encoders on three seen/unseen pairs at 10 and 100 demos, 10K steps a
  # cell (a twentieth of the paper's), 50 val episodes per checkpoint, 100 test episodes.
  gpu:
    description: >-
      about a day on one GPU (an estimate, not measured): Transporter-only and CLIPort with
      pretrained encoders, three seen/unseen task pairs, 10 and 100 demos, 10K steps with the
      paper's numerics, 50 val / 100 test episodes.
    rows:
      - {label: Transporter-only, preset: transporter}
      - {label: CLIPort (single), preset: cliport}
    tasks: [put-block-in-bowl-seen-colors, put-block-in-bowl-unseen-colors,
            stack-block-pyramid-seq-seen-colors, stack-block-pyramid-seq-unseen-colors,
            packing-seen-google-objects-seq, packing-unseen-google-objects-seq]
    demos: [10, 100]
    train: {steps: 10000, batch_size: 1, save_steps: [2000, 5000, 10000]}
    eval: {val_episodes: 50, test_episodes: 100, workers: 4}
    data: {train: 100, val: 50, test: 100, workers: 4}
