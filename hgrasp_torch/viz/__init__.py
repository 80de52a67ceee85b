"""hgrasp_torch.viz (see README's architecture section)."""
