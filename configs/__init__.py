"""Configs shipped with nmpcgen (package data ``nmpcgen.configs``; read via nmpcgen.resources)."""
