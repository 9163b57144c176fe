"""Self-supervised training of RIDE (paper, sections Method and Implementation details).

``data``: image sources (folders, videos), border masking, resizing; ``pairs``: homography
pair sampling, photometric augmentation, correspondences and ground-truth orientations;
``losses``: the orientation, description and keypoint losses; ``trainer``: the training
loop with checkpoints, validation, logging and DDP.
"""
