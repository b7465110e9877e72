"""The ``pbd`` command run in this process as a user's shell runs it: the console script that
the installed package declares (pyproject.toml's [project.scripts]), found by name through
importlib.metadata. Tests of what a command prints and which exit code it gives call it; tests
of what a stage computes call pbd.pipeline."""

from importlib.metadata import entry_points

(_script,) = entry_points(group="console_scripts", name="pbd")
main = _script.load()  # main(argv) -> exit code
