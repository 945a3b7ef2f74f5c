# Untrained-Sem (paper ablation): RN50-BERT with randomly initialised, frozen encoders; the
# tokenizer stays the pretrained one.
extends: rn50_bert
streams:
  semantic:
    vision: {weights: null}
    text: {weights: null}
