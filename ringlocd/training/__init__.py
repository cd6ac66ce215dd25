"""Training data and training of the learned ring detector (issue 4).

Only ``net`` and ``train`` import torch, which lives in the optional ``train`` extra
(``pip install -e '.[train]'``). ``scenes`` and ``augment`` are numpy and OpenCV only, because the
detector bench draws its held-out set with them and must run where torch is not installed.
"""
