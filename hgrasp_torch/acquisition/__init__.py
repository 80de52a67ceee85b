"""hgrasp_torch.acquisition (see README's architecture section)."""
