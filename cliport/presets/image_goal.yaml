# Image-goal Transporter (paper baseline): conditioned on a goal image instead of language.
extends: transporter
goal: image
pick: {type: attention_image_goal}
place: {type: transport_image_goal}
