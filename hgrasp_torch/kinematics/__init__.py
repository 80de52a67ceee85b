"""hgrasp_torch.kinematics (see README's architecture section)."""
