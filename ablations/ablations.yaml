# Paper appendix "Ablations and Baselines": stack-block-pyramid-seq and packing-google-objects-seq
# (seen and unseen) with the eight one- and two-stream methods.
name: ablations
title: "Ablations and baselines (paper appendix table)"
split: test
rows:
  - {label: One-Stream Transporter, preset: transporter}
  - {label: One-Stream CLIP, preset: clip_only}
  - {label: One-Stream Language Transporter, preset: transporter_lang}
  - {label: One-Stream Image-Goal Transporter, preset: image_goal}
  - {label: Two-Stream CLIP-Transporter w/o skips, preset: cliport_woskip}
  - {label: Two-Stream Untrained-Sem-Transporter, preset: untrained_rn50_bert}
  - {label: Two-Stream RN50-BERT-Transporter, preset: rn50_bert}
  - {label: Two-Stream CLIP-Transporter (ours), preset: cliport}
tasks:
  - stack-block-pyramid-seq-seen-colors
  - stack-block-pyramid-seq-unseen-colors
  - packing-seen-google-objects-seq
  - packing-unseen-google-objects-seq
demos: [1, 10, 100, 1000]
seeds: [0]
train: {steps: 201000, batch_size: 1}
eval: {val_episodes: 100, test_episodes: 100, workers: 1}
data: {train: 1000, val: 100, test: 100, workers: 4}
# The paper's reported score of every cell the table defines (row label -> task -> one value
# per count in paper.demos), printed beside ours. Paper appendix table "Ablations and Baselines" (test scores, 100 episodes), as printed there:
# its One-Stream CLIP packing-*-objects-seq values are Table 1's CLIP-only *-group values.
paper:
  demos: [1, 10, 100, 1000]
  scores:
    One-Stream Transporter:
      stack-block-pyramid-seq-seen-colors: [4.5, 2.3, 5.2, 4.5]
      stack-block-pyramid-seq-unseen-colors: [3, 4, 2.3, 5.8]
      packing-seen-google-objects-seq: [26.2, 39.7, 45.4, 46.3]
      packing-unseen-google-objects-seq: [19.9, 29.8, 28.7, 37.3]
    One-Stream CLIP:
      stack-block-pyramid-seq-seen-colors: [6.3, 28.7, 55.7, 54.8]
      stack-block-pyramid-seq-unseen-colors: [2, 12.2, 18.3, 19.5]
      packing-seen-google-objects-seq: [52.5, 62, 89.6, 92.7]
      packing-unseen-google-objects-seq: [43.4, 65.9, 73.1, 70]
    One-Stream Language Transporter:
      stack-block-pyramid-seq-seen-colors: [0, 0, 0, 0]
      stack-block-pyramid-seq-unseen-colors: [0, 0, 0, 0]
      packing-seen-google-objects-seq: [0, 0, 0, 0.2]
      packing-unseen-google-objects-seq: [0.1, 0.1, 0, 0]
    One-Stream Image-Goal Transporter:
      stack-block-pyramid-seq-seen-colors: [1.8, 1.3, 7, 6.8]
      stack-block-pyramid-seq-unseen-colors: [2.5, 4.7, 4.2, 4.8]
      packing-seen-google-objects-seq: [64.5, 67, 81.8, 85.4]
      packing-unseen-google-objects-seq: [47.7, 62.8, 71, 83.3]
    "Two-Stream CLIP-Transporter w/o skips":
      stack-block-pyramid-seq-seen-colors: [0, 4.3, 3.8, 3.3]
      stack-block-pyramid-seq-unseen-colors: [4.2, 5.2, 3.2, 2.5]
      packing-seen-google-objects-seq: [22.9, 26.1, 36.9, 38.9]
      packing-unseen-google-objects-seq: [24.4, 29.9, 33.7, 38.3]
    Two-Stream Untrained-Sem-Transporter:
      stack-block-pyramid-seq-seen-colors: [3, 12.7, 61.5, 51.2]
      stack-block-pyramid-seq-unseen-colors: [1, 6.8, 17.2, 15.7]
      packing-seen-google-objects-seq: [28.8, 40.5, 67.1, 79.7]
      packing-unseen-google-objects-seq: [27.2, 34.7, 33, 34.8]
    Two-Stream RN50-BERT-Transporter:
      stack-block-pyramid-seq-seen-colors: [5.3, 35, 89, 97.5]
      stack-block-pyramid-seq-unseen-colors: [6.2, 12.2, 21.5, 30.7]
      packing-seen-google-objects-seq: [32.9, 48.4, 87.9, 94]
      packing-unseen-google-objects-seq: [29.3, 48.5, 48.3, 56.1]
    "Two-Stream CLIP-Transporter (ours)":
      stack-block-pyramid-seq-seen-colors: [28.3, 64.7, 93.3, 98.8]
      stack-block-pyramid-seq-unseen-colors: [13.7, 24.3, 31.2, 41.3]
      packing-seen-google-objects-seq: [14.8, 59.5, 86.8, 96.2]
      packing-unseen-google-objects-seq: [27.2, 50, 65.5, 71.9]
scales:
  # Finishes on a CPU: one task, the methods that need no pretrained weights or vocabulary files
  # (random-init CLIP), 12 place rotations, a few demos, steps and episodes.
  smoke:
    description: >-
      smoke test of the pipeline (20 training steps, 2 episodes per split, 12 place rotations, random-init CLIP): scores near 0 are expected, and no cell says anything about the method.
    rows:
      - {label: One-Stream Transporter, preset: transporter}
      - {label: One-Stream Image-Goal Transporter, preset: image_goal}
      - {label: Two-Stream CLIP-Transporter (ours), preset: cliport,
         overrides: ["streams.semantic.vision.weights=null", "streams.semantic.text.weights=null"]}
    tasks: [stack-block-pyramid-seq-seen-colors]
    demos: [1, 2]
    seeds: [0]
    train: {steps: 20, batch_size: 2, save_steps: [10, 20]}
    eval: {val_episodes: 2, test_episodes: 2}
    data: {train: 2, val: 2, test: 2, workers: 1}
    overrides: ["place.n_rotations=12"]
