"""Robot brains: tasks, observer, controller and desired references (pure numpy)."""
