"""Stage ``body``: person mask, keypoints and a body-model fit in the sample camera frame."""
