"""The edges of corridor: the ``corridor`` command line (and, later, the REST service).

Values enter here, are validated once, become frozen configs, and go to the ``run`` functions of
``workers`` and ``training``. Nothing imports ``services``.
"""
