"""Importers: other tools' logs and datasets turned into augbot recordings."""
