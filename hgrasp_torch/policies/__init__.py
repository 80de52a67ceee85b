"""hgrasp_torch.policies (see README's architecture section)."""
