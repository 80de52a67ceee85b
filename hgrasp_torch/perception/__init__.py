"""hgrasp_torch.perception (see README's architecture section)."""
