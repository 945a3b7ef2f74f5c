# Transporter-only (paper baseline "One-Stream Transporter"): the spatial stream alone on RGB-D,
# no language.
extends: cliport
goal: none
streams:
  type: one_stream
  net: {type: resnet43_8s}
pick: {output_fusion: null}
place: {output_fusion: null}
