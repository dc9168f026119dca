"""Depth-image segmentation of workpiece B (seed 002 section 3.1): the scene generator and
dataset (``scene``, ``dataset``), the improved U-net with attention feature fusion and a plain
U-net (``models``), focal loss (``loss``), Acc / Dice (``metrics``), training (``train``),
segmenters behind one interface (``predict``: the trained nets and the geometric baseline of
``geometric``). torch is imported only by ``models``, ``loss``, ``train`` and the net segmenter."""
