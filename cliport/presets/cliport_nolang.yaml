# CLIPort without language (paper's demo-conditioned table): two streams with laterals, no
# language fusion.
extends: cliport
goal: none
streams:
  semantic: {text: null}
