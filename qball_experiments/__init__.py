"""Experiments and campaigns: many in-process flights, their statistics, tables and figures."""
