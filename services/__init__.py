"""Entry points: thin shells that wire the pure cores in `common` to Zenoh, files and clocks."""
