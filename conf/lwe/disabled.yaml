# No low-wind effect (the default; a disabled block is not part of the run identity).
name: disabled
enabled: false
modes: []
