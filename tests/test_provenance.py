"""The host-steal share recorded by the timing benchmarks (torchrl_ood.provenance.HostSteal)."""
from torchrl_ood.provenance import HostSteal


def _stat(path, user, idle, steal, guest):
    # user nice system idle iowait irq softirq steal guest guest_nice
    path.write_text(f"cpu  {user} 0 0 {idle} 0 0 0 {steal} {guest} 0\ncpu0 1 2 3 4 5 6 7 8 0 0\n")


def test_steal_share_is_the_steal_column_over_the_wanted_cpu_time(tmp_path):
    """Catches: the share read from another column (guest), or taken over all CPU time, idle included (0.2 here:
    an idle second core would hide the steal that the running job suffers)."""
    stat = tmp_path / "stat"
    _stat(stat, user=100, idle=800, steal=100, guest=7)
    with HostSteal(str(stat)) as steal:
        _stat(stat, user=300, idle=1000, steal=200, guest=500)  # +200 user, +200 idle, +100 steal
    assert steal.share == 100 / 300


def test_steal_share_is_none_without_proc_stat(tmp_path):
    """Catches: a crash (or a made-up 0 %) on a machine without /proc/stat."""
    with HostSteal(str(tmp_path / "missing")) as steal:
        pass
    assert steal.share is None
