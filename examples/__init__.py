"""The example residual model shipped with nmpcgen (package data ``nmpcgen.examples``)."""
