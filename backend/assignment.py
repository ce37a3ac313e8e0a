"""Minimum-cost assignment, compiled (``jit.kernel``), for the association's per-view matching: the
rectangular assignment itself and the gated form the association uses (pairs above a gate never assigned)."""
import numpy as np

from .jit import kernel


@kernel
def assignment(cost):
    """The minimum-cost assignment of the rows of cost (R, K), R <= K, to distinct columns: each row's column.

    Shortest augmenting paths with dual potentials (Jonker-Volgenant as in Crouse 2016, the algorithm of
    scipy's linear_sum_assignment, whose optimum it finds), written here because ``associate`` runs it once
    per view in each of two passes: scipy's, called from Python between kernels, made that 2 V scipy and
    kernel calls per frame set, association at 4 cameras / 1 person 0.23 ms against 0.08 ms with the whole
    loop compiled (``edgepose bench backend``; 16 / 6 1.5 -> 0.8 ms)."""
    R, K = cost.shape
    u, v = np.zeros(R), np.zeros(K)
    col_of_row, row_of_col, path = np.full(R, -1), np.full(K, -1), np.full(K, -1)
    shortest = np.empty(K)
    row_seen, col_seen = np.zeros(R, dtype=np.bool_), np.zeros(K, dtype=np.bool_)
    for start in range(R):
        shortest[:] = np.inf
        row_seen[:] = False
        col_seen[:] = False
        i, low, sink = start, 0.0, -1
        while sink < 0:  # Dijkstra over the reduced costs until a free column is reached
            row_seen[i] = True
            best, nearest = np.inf, -1
            for j in range(K):
                if col_seen[j]:
                    continue
                reduced = low + cost[i, j] - u[i] - v[j]
                if reduced < shortest[j]:
                    shortest[j], path[j] = reduced, i
                if shortest[j] < best or (shortest[j] == best and row_of_col[j] < 0):
                    best, nearest = shortest[j], j
            low = best
            col_seen[nearest] = True
            if row_of_col[nearest] < 0:
                sink = nearest
            else:
                i = row_of_col[nearest]
        u[start] += low
        for i in range(R):
            if row_seen[i] and i != start:
                u[i] += low - shortest[col_of_row[i]]
        for j in range(K):
            if col_seen[j]:
                v[j] -= low - shortest[j]
        j = sink
        while True:  # augment along the path
            i = path[j]
            row_of_col[j] = i
            col_of_row[i], j = j, col_of_row[i]
            if i == start:
                break
    return col_of_row


@kernel
def assign_within(cost, gate: float):
    """The minimum-cost assignment of the rows of cost (H, B) to distinct columns with pairs above gate
    vetoed (cost 1e6 to the assignment): each row's column, -1 where none within the gate."""
    H, B = cost.shape
    chosen = np.full(H, -1)
    if H == 0 or B == 0:
        return chosen
    vetoed = np.empty((H, B) if H <= B else (B, H))  # the rows of the assignment are the shorter side
    for h in range(H):
        for b in range(B):
            value = cost[h, b] if cost[h, b] <= gate else 1e6
            if H <= B:
                vetoed[h, b] = value
            else:
                vetoed[b, h] = value
    picked = assignment(vetoed)
    for i in range(len(picked)):
        h, b = (i, picked[i]) if H <= B else (picked[i], i)
        if cost[h, b] <= gate:
            chosen[h] = b
    return chosen
