"""Thin command line: each module turns arguments into one library call."""
