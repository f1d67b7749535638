"""Task recipes and factorizations, shipped as data (TOML) with the installed package."""
