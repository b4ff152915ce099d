"""Behaviour cloning beside the rollout room: the scripted expert's demonstrations (:mod:`.demos`) and
the training of TinyVLA (:mod:`.tinyvla`) and SmolVLA (:mod:`.smolvla`) on them. ``policies/`` holds
inference only; nothing below this room imports it."""
