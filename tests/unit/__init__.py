"""Unit tests of the public API of fesph_fenicsx (a package, so that its module names cannot
clash with those of the other test directories)."""
