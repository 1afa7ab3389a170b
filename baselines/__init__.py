"""Image-based place-recognition baselines, trained from scratch on our world, for the paper's comparison
(sections 4.4-4.5, Figures 6 and 7: the graph model against NetVLAD, AMOSNet and DBoW2), and the steps of
the benchmark scripts under ``bench/`` (which import them; no script imports another).

Modules:
    base          the common interface (``ImageDescriptor``): ``fit(frames, places)``, ``describe(frames)``
                  (``[N, D]`` float32, unit L2 rows), ``similarity(query, db)``, ``descriptor_bytes``.
    bow           ``BagOfWords``: DBoW2-style bag of binary words (Galvez-Lopez & Tardos 2012): OpenCV ORB,
                  a hierarchical vocabulary by k-majority clustering in Hamming space, tf-idf weights,
                  DBoW2's L1 score. numpy and OpenCV only.
    cnn           ``AMOSNetLike`` (Chen et al. 2017: a CNN trained to classify places, its conv5 features
                  pooled as the descriptor) and ``NetVLADLike`` (Arandjelovic et al. 2016: a CNN with a
                  NetVLAD layer trained with a triplet ranking loss on place labels). Needs torch (the
                  ``train`` extra). No pretrained ImageNet weights are available offline here: both train
                  from scratch. ``cnn_training`` holds their input tensors, augmentation, batches and loss.
    graph_method  ``GraphMethod``: the graph model (ONNX, lean runtime) as one more ``ImageDescriptor``.
    protocol      traversals, the paper's query settings and the splits (which frames do what).
    compare       the steps of ``bench/vpr_compare.py``, which runs all of them on the same splits.

The other benchmarks' steps: ``generalisation`` (``bench/generalisation.py``), ``placedb_timing``
(``bench/placedb.py`` and ``bench/runtime.py``), ``service_load`` (``bench/service.py``), and ``report``
(what the scripts' results files share: the command line, the machine, cells, writing them).
"""

from __future__ import annotations
