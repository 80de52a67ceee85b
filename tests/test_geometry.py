import torch

from hgrasp_torch.geometry import quat_multiply


def _matrix(q):
    """Rotation matrix of a unit (w, x, y, z) quaternion, written out independently."""
    w, x, y, z = q
    return torch.tensor([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ], dtype=torch.float64)


def test_product_composes_rotations_b_first_then_a():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(32, 4, generator=g, dtype=torch.float64)
    b = torch.randn(32, 4, generator=g, dtype=torch.float64)
    a, b = a / a.norm(dim=-1, keepdim=True), b / b.norm(dim=-1, keepdim=True)
    ab = quat_multiply(a, b)
    torch.testing.assert_close(ab.norm(dim=-1), torch.ones(32, dtype=torch.float64))
    for i in range(32):
        torch.testing.assert_close(_matrix(ab[i]), _matrix(a[i]) @ _matrix(b[i]))


def test_identity_and_broadcasting():
    q = torch.randn(5, 1, 4, dtype=torch.float64)
    one = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(quat_multiply(one, q), q)
    torch.testing.assert_close(quat_multiply(q, one), q)
    assert quat_multiply(q, torch.randn(3, 4, dtype=torch.float64)).shape == (5, 3, 4)
