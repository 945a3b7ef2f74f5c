# CLIPort without skip connections from the CLIP encoder (paper ablation).
extends: cliport
streams:
  semantic: {skips: false}
