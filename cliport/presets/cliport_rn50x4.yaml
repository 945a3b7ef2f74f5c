# Example: CLIPort with a larger CLIP ResNet, RN50x4 (OpenAI weights), for vision and text.
extends: cliport
streams:
  semantic:
    vision: {type: open_clip, model: RN50x4-quickgelu, weights: openai}
    text: {type: open_clip_text, model: RN50x4-quickgelu, weights: openai}
