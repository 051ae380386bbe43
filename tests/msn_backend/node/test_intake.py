"""The intake ledger alone: duplicates, reused seqs, the contiguous (ack) point and bounded digest memory."""

from msn_backend.node.intake import Seen, SeqLedger


def test_a_resend_is_a_duplicate_and_a_reused_seq_a_conflict():
    ledger = SeqLedger()
    assert ledger.check("fe", 0, 111) is Seen.NEW
    ledger.record("fe", 0, 111)
    assert ledger.check("fe", 0, 111) is Seen.DUPLICATE
    assert ledger.check("fe", 0, 222) is Seen.CONFLICT
    assert ledger.check("other", 0, 222) is Seen.NEW  # seqs are per source


def test_the_contiguous_point_waits_for_the_gap():
    ledger = SeqLedger()
    for seq in (0, 1, 3, 4):
        ledger.record("fe", seq, seq)
    assert ledger.contiguous["fe"] == 1 and ledger.seen("fe", 4) and not ledger.seen("fe", 2)
    ledger.record("fe", 2, 2)
    assert ledger.contiguous["fe"] == 4


def test_digests_are_kept_for_a_window_below_the_ack_point_only():
    ledger = SeqLedger(digest_window=5)
    for seq in range(40):
        ledger.record("fe", seq, seq)
    assert ledger.digests_held("fe") <= 6
    assert ledger.check("fe", 38, 999) is Seen.CONFLICT  # inside the window: still compared
    assert ledger.check("fe", 2, 999) is Seen.DUPLICATE  # long acknowledged: a plain duplicate
