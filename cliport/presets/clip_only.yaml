# CLIP-only (paper baseline "One-Stream CLIP"): the semantic stream alone, RGB and language.
extends: cliport
streams:
  type: one_stream
  net:
    type: lingunet
    vision: {type: clip_rn50, weights: openai}
    text: {type: clip_text, weights: openai}
    lang_fusion: {type: mult}
pick: {output_fusion: null}
place: {output_fusion: null}
