"""Secure aggregation: the server learns the sum of a round's updates, never one update.

The protocol of Bonawitz, Ivanov, Kreuter, Marcedone, McMahan, Patel, Ramage, Segal and Seth,
"Practical Secure Aggregation for Privacy-Preserving Machine Learning", CCS 2017 (Sec. 4, the
semi-honest variant: no consistency-check round, no signatures). One round, clients U:

0. *advertise*: each client makes two X25519 key pairs (``cryptography``): ``c`` to encrypt
   shares to its peers, ``s`` to agree pairwise masks; the server broadcasts the roster U1.
1. *share*: each client draws a self-mask seed ``b``, splits ``b`` and its mask secret key ``s_sk``
   t-of-n with Shamir sharing (pycryptodome's ``Crypto.Protocol.SecretSharing.Shamir``, 16-byte
   secrets: ``s_sk`` is two blocks), encrypts each peer's shares with AES-GCM under the key
   agreed from the ``c`` keys and commits to ``b`` (SHA-256). The server routes the ciphertexts
   (it cannot read them); U2 = the clients whose shares went out.
2. *mask* (the client's upload): y_u = x_u + PRG(b_u) + sum_{v in N(u) & U2, u<v} PRG(s_uv)
   - sum_{v in N(u) & U2, v<u} PRG(s_uv) mod 2^bits, x_u the fixed-point update (:mod:`fedrsu.fl.privacy.quantize`),
   PRG = AES-CTR keyed by HKDF of the X25519 agreement. U3 = the clients whose masked input arrived.
3. *unmask*: every survivor sends its shares of b_v for v in U3 and of s_sk_v for v in U2 \\ U3
   (never both for one client, and only if |U3| >= t). The server rebuilds each b_v (checked
   against its commitment) and each dropped client's s_sk (checked against its public key), removes
   the self masks and the dropped clients' pairwise masks, and is left with sum x_u exactly.

Neighbourhoods N(u): every other client of the round, or (rounds larger than ``degree + 1``) SecAgg+'s
sparse random graph (Bell et al., CCS 2020), so a client's work grows with its degree, not with the round:
it masks with and shares its secrets among its neighbours only, t-of-(degree + 1).

A wrong share gives a secret that fails its check, and too few shares cannot rebuild one: both
raise :class:`SecAggError` (the round fails, it never yields a wrong sum).
"""
from __future__ import annotations

import hashlib
import math
import os
import struct
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
from Crypto.Protocol.SecretSharing import Shamir
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey, X25519PublicKey
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from fedrsu.fl.privacy.quantize import ring_add, ring_dtype, ring_mask

BLOCK = 16  # bytes of one Shamir secret (pycryptodome's size)
_SHARE = struct.Struct(f"<I{BLOCK}s{BLOCK}s{BLOCK}s")  # Shamir index, s_sk block 0, s_sk block 1, b


class SecAggError(RuntimeError):
    """A secure-aggregation round cannot produce a trustworthy sum (too few clients or shares, a
    wrong share, a malformed message); the round fails before any state changes."""


@dataclass(frozen=True)
class Advert:
    """Stage 0 reply: a client's two public keys (raw X25519 bytes)."""

    enc_pk: bytes
    mask_pk: bytes


@dataclass(frozen=True)
class RoundSetup:
    """Stage 1 request: the round, the roster U1 (client -> keys), each client's neighbours (the clients it
    masks with and shares its secrets among) and the threshold t of a neighbourhood's shares."""

    round: int
    roster: Mapping[str, Advert]
    neighbours: Mapping[str, tuple[str, ...]]
    threshold: int

    def group(self, owner: str) -> list[str]:
        """The holders of ``owner``'s shares: its neighbours and itself, sorted (position + 1 = share index)."""
        return sorted((*self.neighbours[owner], owner))

    def index(self, owner: str, holder: str) -> int:
        return self.group(owner).index(holder) + 1


def neighbourhoods(clients: list[str], degree: int, rng: np.random.Generator) -> dict[str, tuple[str, ...]]:
    """Every other client when the round has at most ``degree + 1`` clients (Bonawitz et al.); else SecAgg+'s
    sparse graph (Bell, Bonawitz, Gascon, Lepoint and Raykova, "Secure Single-Server Aggregation with
    (Poly)Logarithmic Overhead", CCS 2020): a circulant graph of even degree over a random order."""
    ids = sorted(clients)
    if len(ids) <= degree + 1:
        return {c: tuple(v for v in ids if v != c) for c in ids}
    order = [ids[i] for i in rng.permutation(len(ids))]
    half, n = (degree + 1) // 2, len(order)
    out: dict[str, set[str]] = {c: set() for c in ids}
    for i, c in enumerate(order):
        for j in range(1, half + 1):
            out[c] |= {order[(i + j) % n], order[(i - j) % n]}
    return {c: tuple(sorted(v)) for c, v in out.items()}


@dataclass(frozen=True)
class ShareMessage:
    """Stage 1 reply: a commitment to b and one AES-GCM ciphertext per peer (server-routed)."""

    commitment: bytes
    ciphertexts: Mapping[str, bytes]


@dataclass(frozen=True)
class Share:
    """One client's share of another client's secrets (two blocks of s_sk, one of b)."""

    index: int
    s_sk: tuple[bytes, bytes]
    b: bytes


@dataclass(frozen=True)
class UnmaskReply:
    """Stage 3 reply of a survivor: its shares of b for the survivors, of s_sk for the dropped."""

    holder: str
    b: Mapping[str, tuple[int, bytes]]
    s_sk: Mapping[str, tuple[int, bytes, bytes]]


def _kdf(secret: bytes, info: bytes) -> bytes:
    return HKDF(algorithm=hashes.SHA256(), length=32, salt=None, info=info).derive(secret)


def _pair_info(label: bytes, round_idx: int, a: str, b: str) -> bytes:
    lo, hi = sorted((a, b))
    return b"|".join((label, str(round_idx).encode(), lo.encode(), hi.encode()))


def _commit(round_idx: int, client_id: str, b: bytes) -> bytes:
    return hashlib.sha256(b"|".join((b"fedrsu/secagg/b", str(round_idx).encode(), client_id.encode(), b))).digest()


def prg(key: bytes, length: int, bits: int) -> np.ndarray:
    """``length`` pseudorandom ring elements: the AES-CTR keystream of ``key`` (a fresh key per
    use: pairwise keys are derived per round and pair, b is drawn per round)."""
    dtype = ring_dtype(bits)
    enc = Cipher(algorithms.AES(key), modes.CTR(b"\0" * 16)).encryptor()
    stream = enc.update(bytes(length * dtype.itemsize)) + enc.finalize()
    return np.frombuffer(stream, dtype=dtype) & dtype.type(ring_mask(bits))


def _sign(u: str, v: str) -> int:
    """u adds PRG(s_uv) for peers v above it and subtracts it for peers below it."""
    return 1 if u < v else -1


def _ad(round_idx: int, sender: str, holder: str) -> bytes:
    return b"|".join((b"fedrsu/secagg/share", str(round_idx).encode(), sender.encode(), holder.encode()))


class SecAggClient:
    """One client's side of one round; its secrets never leave it except as encrypted shares."""

    def __init__(self, client_id: str, round_idx: int, bits: int):
        self.client_id, self.round, self.bits = client_id, round_idx, bits
        self._enc = X25519PrivateKey.generate()
        self._mask = X25519PrivateKey.generate()
        self._b = os.urandom(BLOCK)
        self._setup: RoundSetup | None = None
        self._inbox: dict[str, bytes] = {}
        self._own: Share | None = None
        self._pair_keys: dict[str, bytes] = {}
        self._u2: tuple[str, ...] = ()
        self._masked = False
        self._unmasked = False

    def advertise(self) -> Advert:
        return Advert(self._enc.public_key().public_bytes_raw(), self._mask.public_key().public_bytes_raw())

    def _peer_key(self, peer: str) -> bytes:
        pk = X25519PublicKey.from_public_bytes(self._setup.roster[peer].enc_pk)
        return _kdf(self._enc.exchange(pk), _pair_info(b"fedrsu/secagg/enc", self.round, self.client_id, peer))

    def share(self, setup: RoundSetup) -> ShareMessage:
        """Stage 1: Shamir-share b and s_sk t-of-n over its neighbourhood, each peer's shares encrypted."""
        me = self.client_id
        if setup.round != self.round or setup.roster.get(me) != self.advertise():
            raise SecAggError(f"client '{me}': the roster of round {setup.round} does not carry its own keys")
        group, t = setup.group(me), setup.threshold
        if not 2 <= t <= len(group) or not set(group) <= set(setup.roster):
            raise SecAggError(f"client '{me}': threshold {t} is not in [2, {len(group)}] or a neighbour has no keys")
        self._setup = setup
        sk = self._mask.private_bytes_raw()
        splits = [Shamir.split(t, len(group), block) for block in (sk[:BLOCK], sk[BLOCK:], self._b)]
        out: dict[str, bytes] = {}
        for i, peer in enumerate(group):
            (idx, s0), (_, s1), (_, bb) = splits[0][i], splits[1][i], splits[2][i]
            if peer == self.client_id:
                self._own = Share(idx, (s0, s1), bb)
                continue
            nonce = os.urandom(12)
            out[peer] = nonce + AESGCM(self._peer_key(peer)).encrypt(
                nonce, _SHARE.pack(idx, s0, s1, bb), _ad(self.round, self.client_id, peer))
        return ShareMessage(_commit(self.round, self.client_id, self._b), out)

    def receive(self, ciphertexts: Mapping[str, bytes], u2: list[str] | tuple[str, ...]) -> None:
        """The shares routed to this client and U2 (the clients whose shares went out)."""
        if self._setup is None:
            raise SecAggError(f"client '{self.client_id}': shares received before its own were sent")
        u2 = tuple(sorted(u2))
        mine = set(self._setup.group(self.client_id)) & set(u2)
        if self.client_id not in u2 or not set(u2) <= set(self._setup.roster) or len(mine) < self._setup.threshold:
            raise SecAggError(f"client '{self.client_id}': U2 is not a roster subset holding it and at least "
                              f"{self._setup.threshold} of its neighbourhood")
        self._inbox = {v: ciphertexts[v] for v in mine if v != self.client_id and v in ciphertexts}
        self._u2 = tuple(sorted(mine))  # U2 as far as this client's neighbourhood goes
        for v in sorted(mine):
            if v != self.client_id:
                pk = X25519PublicKey.from_public_bytes(self._setup.roster[v].mask_pk)
                self._pair_keys[v] = _kdf(self._mask.exchange(pk), _pair_info(b"fedrsu/secagg/mask", self.round,
                                                                              self.client_id, v))

    def mask(self, q: np.ndarray) -> np.ndarray:
        """Stage 2: the masked input y_u (once per round)."""
        if not self._u2 or self._masked:
            raise SecAggError(f"client '{self.client_id}': mask() before receive() or twice in round {self.round}")
        q = np.asarray(q, dtype=ring_dtype(self.bits))
        y = ring_add(q, prg(self._b, q.size, self.bits), self.bits)
        for v, key in self._pair_keys.items():
            y = ring_add(y, prg(key, q.size, self.bits), self.bits, _sign(self.client_id, v))
        self._masked = True
        return y

    def _open(self, sender: str) -> Share:
        if sender == self.client_id:
            return self._own
        if sender not in self._inbox:
            raise SecAggError(f"client '{self.client_id}' holds no share of '{sender}'")
        ct = self._inbox[sender]
        try:
            plain = AESGCM(self._peer_key(sender)).decrypt(ct[:12], ct[12:], _ad(self.round, sender, self.client_id))
        except InvalidTag as exc:
            raise SecAggError(f"client '{self.client_id}': the share from '{sender}' does not decrypt "
                              "(tampered or misrouted)") from exc
        idx, s0, s1, bb = _SHARE.unpack(plain)
        return Share(idx, (s0, s1), bb)

    def unmask(self, survivors: list[str], dropped: list[str]) -> UnmaskReply:
        """Stage 3: shares of b for survivors, of s_sk for dropped clients; refuses requests that
        would reveal both secrets of one client, or an individual input."""
        s, d = set(survivors), set(dropped)
        group = set(self._setup.group(self.client_id))
        if self._unmasked or not self._masked:
            raise SecAggError(f"client '{self.client_id}': unmask() without its masked input, or twice")
        if s & d or (s | d) & group != set(self._u2) or self.client_id not in s:
            raise SecAggError(f"client '{self.client_id}': survivors and dropped clients must split U2 "
                              f"{list(self._u2)} (its neighbourhood) with it among the survivors")
        if len(s & group) < self._setup.threshold:
            raise SecAggError(f"client '{self.client_id}': {len(s & group)} survivors in its neighbourhood < "
                              f"threshold {self._setup.threshold}")
        self._unmasked = True
        b = {v: (sh.index, sh.b) for v in sorted(s & group) for sh in [self._open(v)]}
        sk = {v: (sh.index, *sh.s_sk) for v in sorted(d & group) for sh in [self._open(v)]}
        return UnmaskReply(self.client_id, b, sk)


@dataclass
class SecAggServer:
    """The server's side of one round: it routes, counts and rebuilds, and sees only ciphertexts,
    masked inputs and (after the unmask stage) the sum."""

    round: int
    bits: int
    threshold_share: float
    degree: int = 1 << 30  # neighbours per client (SecAgg+); at least the round's size: every other client
    setup_msg: RoundSetup | None = None
    commitments: dict[str, bytes] = field(default_factory=dict)
    u2: tuple[str, ...] = ()

    def setup(self, adverts: Mapping[str, Advert]) -> RoundSetup:
        """U1, the neighbourhoods and t = max(2, ceil(threshold_share * neighbourhood size)) from the stage-0 replies."""
        n = len(adverts)
        if n < 2:
            raise SecAggError(f"round {self.round}: {n} client(s) advertised keys; secure aggregation needs at least 2")
        neighbours = neighbourhoods(list(adverts), self.degree, np.random.default_rng())
        size = min(len(v) for v in neighbours.values()) + 1
        t = max(2, math.ceil(self.threshold_share * size - 1e-9))
        self.setup_msg = RoundSetup(self.round, dict(sorted(adverts.items())), neighbours, t)
        return self.setup_msg

    @property
    def threshold(self) -> int:
        return self.setup_msg.threshold

    def view(self, client_id: str) -> RoundSetup:
        """What one client needs of the setup: the keys of its neighbourhood (O(degree) bytes, not O(n))."""
        s = self.setup_msg
        return RoundSetup(s.round, {v: s.roster[v] for v in s.group(client_id)}, {client_id: s.neighbours[client_id]},
                          s.threshold)

    def within(self, client_id: str, clients: list[str] | tuple[str, ...]) -> list[str]:
        """``clients`` restricted to ``client_id``'s neighbourhood (what it is told of U2, survivors, dropouts)."""
        group = set(self.setup_msg.group(client_id))
        return [c for c in clients if c in group]

    def route(self, messages: Mapping[str, ShareMessage]) -> dict[str, dict[str, bytes]]:
        """U2 = the clients whose shares arrived; each member gets the ciphertexts addressed to it."""
        roster = self.setup_msg.roster
        nb = self.setup_msg.neighbours
        bad = [c for c, m in messages.items() if c not in roster or set(m.ciphertexts) != set(nb[c])]
        if bad:
            raise SecAggError(f"round {self.round}: malformed share messages from {bad}")
        self.u2 = tuple(sorted(messages))
        if len(self.u2) < self.threshold:
            raise SecAggError(f"round {self.round}: only {len(self.u2)} client(s) shared their keys; "
                              f"the threshold is {self.threshold}")
        self.commitments = {c: messages[c].commitment for c in self.u2}
        return {v: {u: messages[u].ciphertexts[v] for u in nb[v] if u in messages} for v in self.u2}

    def split(self, arrived: list[str] | set[str]) -> tuple[list[str], list[str]]:
        """(survivors U3, dropped U2 \\ U3) of the unmask stage; too few survivors fail the round."""
        survivors = [c for c in self.u2 if c in set(arrived)]
        if len(survivors) < self.threshold:
            raise SecAggError(f"round {self.round}: {len(survivors)} masked input(s) arrived, fewer than the "
                              f"threshold {self.threshold}: the sum cannot be unmasked")
        return survivors, [c for c in self.u2 if c not in set(arrived)]

    def _combine(self, owner: str, shares: list[tuple], what: str) -> list[bytes]:
        if len(shares) < self.threshold:
            raise SecAggError(f"round {self.round}: {len(shares)} share(s) of client '{owner}''s {what}, "
                              f"the threshold is {self.threshold}")
        use = sorted(shares)[: self.threshold]
        try:
            return [Shamir.combine([(s[0], s[1 + j]) for s in use]) for j in range(len(use[0]) - 1)]
        except (ValueError, TypeError) as exc:
            raise SecAggError(f"round {self.round}: the shares of client '{owner}''s {what} are malformed: {exc}") from exc

    def unmask(self, masked: Mapping[str, np.ndarray], replies: Mapping[str, UnmaskReply]) -> np.ndarray:
        """The ring sum of the survivors' inputs, every mask removed and every secret checked."""
        survivors, dropped = self.split(list(masked))
        setup = self.setup_msg
        sizes = {np.asarray(masked[c]).size for c in survivors}
        if len(sizes) != 1:
            raise SecAggError(f"round {self.round}: masked inputs of different lengths {sorted(sizes)}")
        size, dtype = sizes.pop(), ring_dtype(self.bits)
        holders = {c: r for c, r in replies.items() if c in survivors and r.holder == c}

        def shares_of(owner: str, kind: str) -> list[tuple]:
            out = []
            for holder, r in holders.items():
                got = (r.b if kind == "b" else r.s_sk).get(owner)
                if got is not None:
                    if holder not in setup.group(owner) or got[0] != setup.index(owner, holder):
                        raise SecAggError(f"round {self.round}: client '{holder}' sent a share of '{owner}' "
                                          f"with index {got[0]}, which it does not hold")
                    out.append(tuple(got))
            return out

        total = np.zeros(size, dtype=dtype)
        for c in survivors:
            total = ring_add(total, np.asarray(masked[c], dtype=dtype), self.bits)
        for u in survivors:
            (b,) = self._combine(u, shares_of(u, "b"), "self-mask seed")
            if _commit(self.round, u, b) != self.commitments[u]:
                raise SecAggError(f"round {self.round}: client '{u}''s rebuilt self-mask seed does not match its "
                                  "commitment: a share is wrong")
            total = ring_add(total, prg(b, size, self.bits), self.bits, -1)
        for v in dropped:
            s0, s1 = self._combine(v, shares_of(v, "s"), "mask key")
            try:
                sk = X25519PrivateKey.from_private_bytes(s0 + s1)
            except ValueError as exc:
                raise SecAggError(f"round {self.round}: client '{v}''s rebuilt mask key is invalid") from exc
            if sk.public_key().public_bytes_raw() != setup.roster[v].mask_pk:
                raise SecAggError(f"round {self.round}: client '{v}''s rebuilt mask key does not match its public "
                                  "key: a share is wrong")
            for w in [w for w in survivors if w in setup.neighbours[v]]:
                pk = X25519PublicKey.from_public_bytes(setup.roster[w].mask_pk)
                key = _kdf(sk.exchange(pk), _pair_info(b"fedrsu/secagg/mask", self.round, v, w))
                total = ring_add(total, prg(key, size, self.bits), self.bits, -_sign(w, v))
        return total
