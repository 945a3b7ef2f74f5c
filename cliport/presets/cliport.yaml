# CLIPort (paper Sec. 3): two-stream FCNs for pick, place-key and place-query. The semantic stream
# is a LingUNet decoder over a frozen CLIP RN50 with Hadamard language fusion, skip connections
# from CLIP and lateral connections from the spatial (Transporter ResNet) stream.
type: pick_place
goal: language
streams:
  type: two_stream
  spatial: {type: resnet45_10s}
  semantic:
    type: lingunet
    vision: {type: clip_rn50, weights: openai}
    text: {type: clip_text, weights: openai}
    lang_fusion: {type: mult}
    skips: true
  laterals: true
pick:
  type: attention
  n_rotations: 1
  output_fusion: {type: add}
place:
  type: transport
  n_rotations: 36
  crop_size: 64
  kernel_dim: 3
  output_fusion: {type: conv}
