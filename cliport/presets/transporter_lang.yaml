# One-stream language Transporter (paper baseline): Transporter whose bottleneck and first two
# decoder stages are conditioned on the instruction's sentence feature.
extends: transporter
goal: language
streams:
  net:
    type: resnet_lang
    text: {type: clip_text, weights: openai}
    lang_fusion: {type: mult}
