"""Training side (PyTorch, the ``train`` extra): GIN + BatchNorm + GSAP x3 and the baseline poolings.

One layer per file: ``gin`` (eq. 1), ``norm`` (masked BatchNorm), ``gsap`` (eqs. 4-9), ``pooling``
(add, mean, max, Set2Set), ``net`` (eq. 10, classifier and embedding head). Inputs follow
``docs/graph-contract.md``.
"""
