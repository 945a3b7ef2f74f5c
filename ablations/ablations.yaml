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
scales:
  # Finishes on a CPU: one task, the methods that need no pretrained weights or vocabulary files
  # (random-init CLIP), 12 place rotations, a few demos, steps and episodes.
  small:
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
