# CLIPort with FiLM instead of Hadamard language fusion (an extra variant of the original code).
extends: cliport
streams:
  semantic:
    lang_fusion: {type: film}
