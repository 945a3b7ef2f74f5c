# RN50-BERT (paper ablation): CLIPort with an ImageNet ResNet50 and DistilBERT instead of CLIP.
extends: cliport
streams:
  semantic:
    vision: {type: imagenet_rn50, weights: IMAGENET1K_V1}
    text: {type: distilbert, weights: distilbert-base-uncased}
    normalize: clip   # the original fed the ImageNet ResNet50 CLIP-normalised RGB
