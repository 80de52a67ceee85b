"""hgrasp_torch.learning (see README's architecture section)."""
