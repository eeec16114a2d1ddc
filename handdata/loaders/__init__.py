"""Loaders that feed training code: hand crops (crops.py), the streaming plan (plan.py), WildHands samples
(wildhands.py), and their PyTorch datasets (torch.py, the `torch` extra)."""
