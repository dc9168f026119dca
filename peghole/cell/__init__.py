"""Jobs that tie the stages together and own the I/O: localize, insert, the assembly cycle."""
