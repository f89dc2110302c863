"""A fixture for tests of small tensor ops: one torch thread.

With several processes sharing the cores, OpenMP's spin-waiting makes every parallel
region of a tiny op wait for descheduled threads; one thread keeps such tests fast.
"""
import pytest
import torch


@pytest.fixture(autouse=True)
def one_torch_thread():
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)
