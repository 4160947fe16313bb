"""Perceptual studies as MetaAvatar ran them (supplementary Sec. 5): side-by-side clips of the
reference method and each other method, HITs, crowd-sourcing export and import, a local web
study, simulated raters, and the perceptual score (PS) with Bradley-Terry strengths and
inter-rater agreement. The folder layout is `avatarbench.study.folder`'s."""
