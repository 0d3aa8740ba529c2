"""Global-descriptor retrieval (faiss) and its geometric re-ranking.

INDEX_KINDS is the registry of faiss index kinds (the style of `supergf.plugins`): each name maps
to the builder `(dim, size, settings) -> faiss index` in `retrieval/index.py`, imported only when
an index of that kind is built, so listing the kinds imports no faiss.
"""

INDEX_KINDS = {
    "auto": "supergf.retrieval.index:auto_index",
    "flat": "supergf.retrieval.index:flat_index",
    "pca": "supergf.retrieval.index:pca_index",
    "pca-ivf": "supergf.retrieval.index:pca_ivf_index",
    "ivf": "supergf.retrieval.index:ivf_flat_index",
    "ivf-pq": "supergf.retrieval.index:ivf_pq_index",
    "hnsw": "supergf.retrieval.index:hnsw_index",
}

# The inverted lists "pca-ivf" searches per query by default (IndexSettings, RetrievalSettings.probes).
PCA_IVF_PROBES = 256
# The candidates "pca-ivf" re-ranks exactly on the full vectors per query (IndexSettings).
PCA_IVF_SHORTLIST = 320

__all__ = ["INDEX_KINDS", "PCA_IVF_PROBES", "PCA_IVF_SHORTLIST"]
