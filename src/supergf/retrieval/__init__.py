"""Global-descriptor retrieval (faiss) and its geometric re-ranking."""
