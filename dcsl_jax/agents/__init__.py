"""Downstream agents on top of the extracted skills."""
