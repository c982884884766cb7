"""The operator's program: command line, capture orchestration and (later) the Qt GUI."""
