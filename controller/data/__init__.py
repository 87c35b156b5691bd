"""Speech training data: phonemes, the coarticulation teacher, TTS engines with exact timings,
the synthetic corpus, voice splits, forced alignment of real speech and importers of captures.

Nothing here imports torch: the corpus is plain numpy files that training (torch) reads.
"""
