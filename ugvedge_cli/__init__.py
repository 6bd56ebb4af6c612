"""The `ugvedge` command line: imports everything, imported by nothing."""
