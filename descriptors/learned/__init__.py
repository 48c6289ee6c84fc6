"""Learned place recognizers (torch, CPU): TriLoc-NetVLAD, IS-CAT, the scan-context-image
dictionary (BGF).

Every method is a ``LearnedRecognizer`` (``descriptors.learned.base``): a network input made
from one place (``prepare``), a torch network that turns a batch of inputs into global
descriptors, and a ``train`` step that `map train` (``pipelines/train.py``) runs on places
sampled at reference poses. Weights live in a safetensors file with a JSON of
hyper-parameters beside it (``descriptors.learned.model_file``); nothing is downloaded.
"""
