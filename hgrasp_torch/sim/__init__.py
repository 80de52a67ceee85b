"""hgrasp_torch.sim (see README's architecture section)."""
