# Example: CLIPort whose semantic stream sees and reads with SigLIP 2 ViT-B/16 (open_clip, webli);
# the ViT's tokens go through the simple feature pyramid, inputs normalised with SigLIP's statistics.
extends: cliport
streams:
  semantic:
    vision: {type: open_clip, model: ViT-B-16-SigLIP2, weights: webli}
    text: {type: open_clip_text, model: ViT-B-16-SigLIP2, weights: webli}
