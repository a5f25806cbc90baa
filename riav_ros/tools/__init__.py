"""Offline tools: replay, evaluation, fine-tuning, demo, bag play, folder-to-bag conversion."""
