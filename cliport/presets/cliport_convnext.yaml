# Example: CLIPort with a ConvNeXt CLIP (open_clip convnext_base_w, LAION-2B) for vision and text.
extends: cliport
streams:
  semantic:
    vision: {type: open_clip, model: convnext_base_w, weights: laion2b_s13b_b82k}
    text: {type: open_clip_text, model: convnext_base_w, weights: laion2b_s13b_b82k}
