"""reach_cli: the adaptive-reach command line, experiments and reports."""

#: The project's version (package.xml and setup.py say the same; test/test_cli.py checks it).
__version__ = "0.1.0"
