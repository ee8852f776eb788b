"""Tuning of a filter's noise parameters: DoE screening, genetic algorithm, fitness, references."""
