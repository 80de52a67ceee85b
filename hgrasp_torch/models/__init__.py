"""hgrasp_torch.models (see README's architecture section)."""
