"""Image-based place-recognition baselines, trained from scratch on our world, for the paper's comparison
(sections 4.4-4.5, Figures 6 and 7: the graph model against NetVLAD, AMOSNet and DBoW2).

Modules:
    base  the common interface (``ImageDescriptor``): ``fit(frames, places)``, ``describe(frames)``
          (``[N, D]`` float32, unit L2 rows), ``similarity(query, db)``, ``descriptor_bytes``.
    bow   ``BagOfWords``: DBoW2-style bag of binary words (Galvez-Lopez & Tardos 2012): OpenCV ORB, a
          hierarchical vocabulary by k-majority clustering in Hamming space, tf-idf weights, DBoW2's L1
          score. numpy and OpenCV only.
    cnn   ``AMOSNetLike`` (Chen et al. 2017: a CNN trained to classify places, its conv5 features pooled
          as the descriptor) and ``NetVLADLike`` (Arandjelovic et al. 2016: a CNN with a NetVLAD layer
          trained with a triplet ranking loss on place labels). Needs torch (the ``train`` extra).
          No pretrained ImageNet weights are available offline here: both train from scratch.

``bench/vpr_compare.py`` runs them and the graph model on the same splits.
"""
