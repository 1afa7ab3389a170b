"""Training side (PyTorch): GIN + BatchNorm + GSAP and baseline poolings."""
