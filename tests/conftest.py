"""Fixtures shared by several test modules."""
import pytest
import torch

#: the compiled caches the suite shares with the user's cache folder (rebuilding them is slow)
SHARED_CACHES = ("torch_extensions", "inductor")


@pytest.fixture(autouse=True, scope="session")
def own_cache_dir(tmp_path_factory):
    """The suite's cache folder (``PCNORMAL_CACHE_DIR``) is its own, so that the network speeds
    its runs store (``pcnormal.estimators.rates``: tiny batches of test models, on a busy
    machine) never become the rates that later time budgets of the user's runs are converted
    at. The compiled kernels' and inductor's folders are links to the user's, so that the suite
    does not rebuild them. Tests that need a cache folder of their own still set their own."""
    from pcnormal.runtime.cache import cache_dir

    user, own = cache_dir(), tmp_path_factory.mktemp("pcnormal-cache")
    for name in SHARED_CACHES:
        try:
            (user / name).mkdir(parents=True, exist_ok=True)
            (own / name).symlink_to(user / name, target_is_directory=True)
        except OSError:          # no user cache to share: the suite builds its own
            pass
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PCNORMAL_CACHE_DIR", str(own))
        yield own


@pytest.fixture
def tiny_weights(tmp_path):
    """A one-block Ours-L weights file at patch size 64 (random init, seed 0): fast to run."""
    from pcnormal.models import build_model, save_weights

    torch.manual_seed(0)
    return save_weights(build_model("ours-l", patch_size=64, n_blocks=1),
                        tmp_path / "tiny.safetensors")


@pytest.fixture(autouse=True)
def no_graph_compiled_yet(monkeypatch):
    """Each test starts with no network graph compiled in its process as far as the compile rule
    knows (``inference.compile_min_queries``): otherwise a test that compiled a model would let
    later tests in the same worker compile the same configuration from one micro-batch, and what
    they run and report would depend on the order of the tests."""
    from pcnormal.estimators import inference

    monkeypatch.setattr(inference, "_compiled_here", set())
