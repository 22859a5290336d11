"""Model service package: the Point-BERT dVAE tokenizer (dvae.py) and, later, the latent dynamics."""
