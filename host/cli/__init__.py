"""The command-line programs of the host side: thin layers over the library."""
