"""Fixtures shared by several test modules."""
import pytest
import torch


@pytest.fixture
def tiny_weights(tmp_path):
    """A one-block Ours-L weights file at patch size 64 (random init, seed 0): fast to run."""
    from pcnormal.models import build_model, save_weights

    torch.manual_seed(0)
    return save_weights(build_model("ours-l", patch_size=64, n_blocks=1),
                        tmp_path / "tiny.safetensors")
