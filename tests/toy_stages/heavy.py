"""A module only the toy stage ``pre`` imports (the runner's preload test)."""
VALUE = 42
