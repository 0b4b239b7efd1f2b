"""Bundled sample files, installed as package data of ``handreplay.recordings``.

Nothing to import here: ``handreplay.formats.bundled`` finds the files (the demo recording and
the default priors) through ``importlib.resources``, in a checkout and in an installed wheel alike.
"""
