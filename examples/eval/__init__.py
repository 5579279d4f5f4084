"""Closed-loop evaluation: :mod:`.metaworld` (layouts of a split, perturbations as a parameter)
and :mod:`.libero` (the benchmark's init states), each recording the split and
``trained_states_evaluated`` of what it scored."""
