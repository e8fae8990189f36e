"""Answering: the relevancy formula (`relevancy`), text against decoded features and 3D selection (`scores`),
answering a scene's label frames and the perfect-feature ceiling (`answer`, `ceiling`), and the viewer."""
