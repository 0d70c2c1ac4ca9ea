"""Task files shipped with contactjax (``peg_in_hole.toml``) and the built-in contact models
usable from task files (:mod:`contactjax.tasks.models`)."""
