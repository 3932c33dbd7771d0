"""Measuring policies: a primitive on held-out episodes of its task (``held_out``, behind
``trainer evaluate`` and ``trainer ship``), and the paper's Tables II/III on the stored
test set (``testset``, ``paper_tables``) through episode runners (``runners``)."""
