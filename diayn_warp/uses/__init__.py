"""Uses of trained skills (from the paper): best skill for a task, hierarchical control, imitation."""
