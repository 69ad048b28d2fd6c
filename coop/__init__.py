"""The `coop` application: the command line, the launcher that composes the components into a run, and one module
per subcommand. It stands above the components (actors/, replay_server/, learner/) and common/, which never import
it (the layering is checked by tests/unit/test_layers.py with import-linter)."""
