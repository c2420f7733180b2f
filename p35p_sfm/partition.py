"""The view graph of a database cut into overlapping clusters of images (partitioned mapping).

The view graph has an image per node and an edge per verified image pair, weighted by its
inlier matches (``two_view_geometries.rows``). Each connected part that is too large is cut by
METIS (``pymetis``, minimum weighted edge cut) into parts of at most ``max_images``; parts that
are small are packed together. Each cluster is then grown by the images across its cut edges,
up to ``overlap`` images from each neighbouring cluster, the most strongly linked first: the
images two clusters share are what their models are merged along (COLMAP's ``SceneClustering``
idea, whose clustering pycolmap does not expose). The partition depends only on the database:
images are taken in image-id order and METIS runs with a fixed seed.

Reads the database with :mod:`sqlite3` only.
"""

from __future__ import annotations

import hashlib
import math
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pymetis

_PAIR_ID_FACTOR = 2147483647
# Two-view geometries that hold no usable geometry (pycolmap's DEGENERATE, WATERMARK, MULTIPLE).
_UNUSABLE_CONFIGS = (1, 7, 8)


@dataclass(frozen=True)
class ViewGraph:
    """Images (by database id order) and their verified pairs."""

    names: list[str]
    edges: np.ndarray  # (E, 2) indices into ``names``, first < second
    weights: np.ndarray  # (E,) verified inlier matches

    def adjacency(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CSR form (``xadj``, ``adjncy``, ``eweights``), both directions of every edge."""
        n = len(self.names)
        heads = np.concatenate([self.edges[:, 0], self.edges[:, 1]])
        tails = np.concatenate([self.edges[:, 1], self.edges[:, 0]])
        weights = np.concatenate([self.weights, self.weights])
        order = np.lexsort((tails, heads))
        xadj = np.zeros(n + 1, dtype=np.int64)
        np.add.at(xadj, heads + 1, 1)
        return np.cumsum(xadj), tails[order], weights[order]


@dataclass(frozen=True)
class Cluster:
    """The images one task maps: its ``core`` (the METIS part) and the ``overlap`` images of
    neighbouring clusters that it is grown by; ``name`` is unique in the partition."""

    name: str
    core: tuple[str, ...]
    overlap: tuple[str, ...]

    @property
    def images(self) -> tuple[str, ...]:
        return self.core + self.overlap

    @property
    def key(self) -> str:
        """A digest of the cluster's images: a kept model is reused only for the same images."""
        return hashlib.sha256("\n".join(sorted(self.images)).encode()).hexdigest()[:12]


def read_view_graph(database_path: Path, min_num_matches: int = 15) -> ViewGraph:
    """The view graph of a COLMAP database: pairs with at least ``min_num_matches`` inliers."""
    with sqlite3.connect(f"file:{Path(database_path)}?mode=ro", uri=True) as db:
        images = db.execute("SELECT image_id, name FROM images ORDER BY image_id").fetchall()
        rows = db.execute(
            f"SELECT pair_id, rows FROM two_view_geometries WHERE rows >= ? "
            f"AND config NOT IN ({', '.join('?' * len(_UNUSABLE_CONFIGS))})",
            (min_num_matches, *_UNUSABLE_CONFIGS),
        ).fetchall()
    index = {image_id: k for k, (image_id, _) in enumerate(images)}
    edges, weights = [], []
    for pair_id, count in rows:
        a, b = index.get(pair_id // _PAIR_ID_FACTOR), index.get(pair_id % _PAIR_ID_FACTOR)
        if a is not None and b is not None and a != b:
            edges.append(sorted((a, b)))
            weights.append(count)
    edge_array = np.array(edges, dtype=np.int64).reshape(-1, 2)
    order = np.lexsort((edge_array[:, 1], edge_array[:, 0]))
    return ViewGraph([name for _, name in images], edge_array[order], np.array(weights, dtype=np.int64)[order])


def partition_view_graph(graph: ViewGraph, max_images: int, overlap: int) -> list[Cluster]:
    """Clusters of at most ``max_images`` core images covering every image of ``graph``, each
    grown by up to ``overlap`` images of each neighbouring cluster (see the module docstring).

    Connected parts that fit are packed together, largest first, into as few clusters as fit;
    an image without verified pairs joins a cluster too (it stays unregistered there).
    """
    if max_images < 2:
        raise ValueError(f"max_images must be at least 2, got {max_images}")
    if overlap < 0:
        raise ValueError(f"overlap must be non-negative, got {overlap}")
    xadj, adjncy, eweights = graph.adjacency()
    parts: list[np.ndarray] = []
    for component in _components(len(graph.names), graph.edges):
        parts.extend(_cut(component, xadj, adjncy, eweights, max_images))
    bins: list[list[int]] = []
    for part in sorted(parts, key=lambda p: (-len(p), int(p[0]))):
        fitting = [b for b in bins if len(b) + len(part) <= max_images]
        if fitting and len(part) < max_images:
            fitting[0].extend(part.tolist())
        else:
            bins.append(part.tolist())
    label = np.empty(len(graph.names), dtype=np.int64)
    for k, members in enumerate(bins):
        label[members] = k
    grown = _overlap(graph, label, len(bins), overlap)
    width = max(2, len(str(len(bins) - 1)))
    return [
        Cluster(
            f"cluster-{k:0{width}d}",
            tuple(graph.names[i] for i in sorted(members)),
            tuple(graph.names[i] for i in grown[k]),
        )
        for k, members in enumerate(bins)
    ]


def partition_database(database_path: Path, max_images: int, overlap: int, min_num_matches: int = 15) -> list[Cluster]:
    """:func:`partition_view_graph` of :func:`read_view_graph`."""
    return partition_view_graph(read_view_graph(database_path, min_num_matches), max_images, overlap)


def _components(n: int, edges: np.ndarray) -> list[np.ndarray]:
    """Connected components (sorted node indices each), in order of their first node."""
    parent = np.arange(n)

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in edges:
        ra, rb = root(int(a)), root(int(b))
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([root(i) for i in range(n)], dtype=np.int64)
    return [np.flatnonzero(roots == r) for r in np.unique(roots)]


def _cut(
    nodes: np.ndarray, xadj: np.ndarray, adjncy: np.ndarray, eweights: np.ndarray, max_images: int
) -> list[np.ndarray]:
    """``nodes`` (one connected part) cut by METIS until every piece holds at most ``max_images``."""
    if len(nodes) <= max_images:
        return [nodes]
    local = {int(node): k for k, node in enumerate(nodes)}
    sub_xadj, sub_adjncy, sub_weights = [0], [], []
    for node in nodes:
        for j in range(xadj[node], xadj[node + 1]):
            neighbour = local.get(int(adjncy[j]))
            if neighbour is not None:
                sub_adjncy.append(neighbour)
                sub_weights.append(int(eweights[j]))
        sub_xadj.append(len(sub_adjncy))
    nparts = math.ceil(len(nodes) / max_images)
    _, membership = pymetis.part_graph(
        nparts, pymetis.CSRAdjacency(sub_xadj, sub_adjncy), eweights=sub_weights, options=pymetis.Options(seed=0)
    )
    membership = _rebalance(np.asarray(membership), nparts, sub_xadj, sub_adjncy, sub_weights, max_images)
    pieces = [nodes[membership == k] for k in range(nparts) if np.any(membership == k)]
    if len(pieces) == 1:  # METIS kept it whole (cannot happen with nparts >= 2 on a connected part)
        return [nodes[:max_images], nodes[max_images:]]
    # A piece still too large (no neighbouring piece had room) is cut again.
    return [small for piece in pieces for small in _cut(piece, xadj, adjncy, eweights, max_images)]


def _rebalance(
    membership: np.ndarray, nparts: int, xadj: list[int], adjncy: list[int], weights: list[int], max_images: int
) -> np.ndarray:
    """METIS's parts made to hold at most ``max_images`` each where neighbouring parts have room.

    METIS balances within a few percent (151 + 149 for two parts of 150 at most): a recut of the
    151 would leave a cluster of one. Instead each part over the limit hands the images on its
    border with the best gain (inliers to the receiving part minus inliers kept) to a neighbouring
    part with room, one at a time.
    """
    membership = membership.copy()
    sizes = np.bincount(membership, minlength=nparts)
    while np.any(sizes > max_images):
        best = None  # (gain, node, target part), the largest gain first, then the smallest node
        for node in np.flatnonzero(sizes[membership] > max_images):
            links = np.zeros(nparts)
            np.add.at(links, membership[adjncy[xadj[node] : xadj[node + 1]]], weights[xadj[node] : xadj[node + 1]])
            for target in np.flatnonzero((links > 0) & (sizes < max_images)):
                gain = links[target] - links[membership[node]]
                if best is None or gain > best[0]:
                    best = (gain, int(node), int(target))
        if best is None:
            break
        _, node, target = best
        sizes[membership[node]] -= 1
        sizes[target] += 1
        membership[node] = target
    return membership


def _overlap(graph: ViewGraph, label: np.ndarray, num_clusters: int, overlap: int) -> list[list[int]]:
    """Per cluster, the images of other clusters it is grown by: from each neighbouring cluster
    (one with a verified pair across the cut) up to ``overlap`` images, one at a time the image
    of that cluster with the most inliers to the cluster grown so far (ties by image order), so
    the growth goes on past the images on the cut while it stays linked."""
    grown: list[list[int]] = [[] for _ in range(num_clusters)]
    if overlap == 0 or not len(graph.edges):
        return grown
    xadj, adjncy, eweights = graph.adjacency()
    a, b = graph.edges[:, 0], graph.edges[:, 1]
    across = label[a] != label[b]
    neighbours = sorted({*zip(label[a][across].tolist(), label[b][across].tolist())})
    for c, d in sorted({*neighbours, *((d, c) for c, d in neighbours)}):
        grown[c].extend(_grow(np.flatnonzero(label == c), label == d, xadj, adjncy, eweights, overlap))
    return [sorted(set(images)) for images in grown]


def _grow(
    members: np.ndarray, candidate: np.ndarray, xadj: np.ndarray, adjncy: np.ndarray, eweights: np.ndarray, limit: int
) -> list[int]:
    """Up to ``limit`` images where ``candidate`` holds, taken one at a time as the one with the
    most inliers to ``members`` and the images taken so far (ties by image order)."""
    links: dict[int, int] = {}
    taken: list[int] = []

    def link(nodes) -> None:
        for node in nodes:
            for j in range(xadj[node], xadj[node + 1]):
                other = int(adjncy[j])
                if candidate[other] and other not in taken:
                    links[other] = links.get(other, 0) + int(eweights[j])

    link(members)
    while links and len(taken) < limit:
        best = min(links, key=lambda i: (-links[i], i))
        del links[best]
        taken.append(best)
        link([best])
    return taken
