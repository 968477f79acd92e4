import numpy as np

from coteach.runtime.sampler import batch_indices, epoch_order


def test_each_epoch_is_a_permutation_and_epochs_differ():
    a, b = epoch_order(3, 0, 50), epoch_order(3, 1, 50)
    assert sorted(a.tolist()) == list(range(50))
    assert not np.array_equal(a, b)
    assert np.array_equal(a, epoch_order(3, 0, 50))


def test_steps_of_an_epoch_cover_the_data_without_repeats():
    seen = [i for s in range(5) for i in batch_indices(7, s, 4, epoch_size=5, size=20)]
    assert sorted(seen) == list(range(20))


def test_indices_are_a_pure_function_of_seed_and_step():
    assert batch_indices(1, 12, 4, 5, 20) == batch_indices(1, 12, 4, 5, 20)
    assert batch_indices(1, 12, 4, 5, 20) != batch_indices(2, 12, 4, 5, 20)
