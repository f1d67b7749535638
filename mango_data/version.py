"""The mango-data version, recorded in every manifest and conversion record."""

__version__ = "0.1.0"
