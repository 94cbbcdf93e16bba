"""Microbenchmarks: one module per target with add_arguments(parser) and run(args) -> dict."""
