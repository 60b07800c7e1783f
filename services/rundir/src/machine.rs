//! What machine a run ran on, and what its kernel offers a 1 kHz loop: CPU, cores, kernel,
//! preemption model, HZ, tickless CPUs, governor, isolated CPUs, virtualisation.
//!
//! Reading is split from interpreting: [`MachineSources::read`] collects the raw text of each
//! source file (`/proc/cpuinfo`, the kernel configuration, sysfs), and [`MachineInfo::from_sources`]
//! is a pure function of that text, so every check is tested on fixture files. Nothing here ever
//! changes the system.

use std::io::Read;
use std::path::Path;

use serde::{Deserialize, Serialize};

/// The raw text of every source the machine block is read from; `None` where the file is absent
/// or unreadable on this machine.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct MachineSources {
    /// `/proc/cpuinfo`.
    pub cpuinfo: Option<String>,
    /// `/proc/sys/kernel/osrelease` (e.g. `6.1.0-18-rt-amd64`).
    pub osrelease: Option<String>,
    /// `/proc/sys/kernel/version` (e.g. `#1 SMP PREEMPT_DYNAMIC ...`).
    pub kernel_version: Option<String>,
    /// The kernel's build configuration: `/boot/config-<release>`, else `/proc/config.gz`.
    pub kernel_config: Option<String>,
    /// `/sys/kernel/realtime` (`1` on a PREEMPT_RT kernel).
    pub sys_kernel_realtime: Option<String>,
    /// `/sys/kernel/debug/sched/preempt` (current dynamic preemption mode, in parentheses).
    pub sched_preempt: Option<String>,
    /// `/proc/cmdline`.
    pub cmdline: Option<String>,
    /// `/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor`.
    pub governor: Option<String>,
    /// `/sys/devices/system/cpu/isolated`.
    pub isolated: Option<String>,
    /// `/sys/devices/system/cpu/nohz_full`.
    pub nohz_full: Option<String>,
    /// `/sys/class/dmi/id/sys_vendor` and `product_name`, joined by a space.
    pub dmi_product: Option<String>,
    /// `/sys/hypervisor/type`.
    pub hypervisor_type: Option<String>,
}

fn read_text(path: &Path) -> Option<String> {
    std::fs::read_to_string(path).ok()
}

fn read_gz(path: &Path) -> Option<String> {
    let file = std::fs::File::open(path).ok()?;
    let mut text = String::new();
    flate2::read::GzDecoder::new(file)
        .read_to_string(&mut text)
        .ok()?;
    Some(text)
}

impl MachineSources {
    /// Reads every source under `root` (`/` for this machine; a fixture tree in tests).
    pub fn read_from(root: &Path) -> Self {
        let at = |p: &str| root.join(p.trim_start_matches('/'));
        let osrelease = read_text(&at("/proc/sys/kernel/osrelease"));
        let kernel_config = osrelease
            .as_deref()
            .and_then(|r| read_text(&at(&format!("/boot/config-{}", r.trim()))))
            .or_else(|| read_gz(&at("/proc/config.gz")));
        let dmi = [
            read_text(&at("/sys/class/dmi/id/sys_vendor")),
            read_text(&at("/sys/class/dmi/id/product_name")),
        ];
        let dmi_product = match dmi {
            [None, None] => None,
            [a, b] => Some(
                [a, b]
                    .into_iter()
                    .flatten()
                    .map(|s| s.trim().to_owned())
                    .collect::<Vec<_>>()
                    .join(" "),
            ),
        };
        Self {
            cpuinfo: read_text(&at("/proc/cpuinfo")),
            osrelease,
            kernel_version: read_text(&at("/proc/sys/kernel/version")),
            kernel_config,
            sys_kernel_realtime: read_text(&at("/sys/kernel/realtime")),
            sched_preempt: read_text(&at("/sys/kernel/debug/sched/preempt")),
            cmdline: read_text(&at("/proc/cmdline")),
            governor: read_text(&at("/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor")),
            isolated: read_text(&at("/sys/devices/system/cpu/isolated")),
            nohz_full: read_text(&at("/sys/devices/system/cpu/nohz_full")),
            dmi_product,
            hypervisor_type: read_text(&at("/sys/hypervisor/type")),
        }
    }

    /// Reads this machine's sources.
    pub fn read() -> Self {
        Self::read_from(Path::new("/"))
    }
}

/// The kernel's preemption model, from the most to the least preemptible.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PreemptionModel {
    /// PREEMPT_RT: fully preemptible, threaded interrupts; what a hard 1 kHz loop wants.
    Rt,
    /// CONFIG_PREEMPT (or dynamic mode `full`): low latency, no RT guarantees.
    Full,
    /// CONFIG_PREEMPT_VOLUNTARY (or dynamic mode `voluntary`).
    Voluntary,
    /// CONFIG_PREEMPT_NONE (or dynamic mode `none`): server kernel, the worst tails.
    None,
    /// No source told.
    Unknown,
}

impl PreemptionModel {
    /// The name printed in reports.
    pub fn name(self) -> &'static str {
        match self {
            Self::Rt => "PREEMPT_RT",
            Self::Full => "full",
            Self::Voluntary => "voluntary",
            Self::None => "none",
            Self::Unknown => "unknown",
        }
    }
}

/// What preemption the kernel runs with, and how that was found out.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Preemption {
    /// The model in effect (as far as the sources tell).
    pub model: PreemptionModel,
    /// Built with PREEMPT_DYNAMIC (the model can be chosen at boot with `preempt=`).
    pub dynamic: bool,
    /// Which source decided: `sys_kernel_realtime`, `debugfs`, `cmdline`, `kernel_config`,
    /// `kernel_version`, or `none`.
    pub source: String,
}

/// Whether the machine is a virtual machine, and what says so.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Virtualization {
    /// `true`: a guest; `false`: no sign of a hypervisor.
    pub virtual_machine: bool,
    /// The evidence (`hypervisor` CPU flag, DMI product, `/sys/hypervisor/type`), or empty.
    pub evidence: Vec<String>,
}

/// The machine block of reports and benchmarks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MachineInfo {
    /// CPU model name (`/proc/cpuinfo`), or `unknown`.
    pub cpu_model: String,
    /// Logical CPUs (`processor` entries in `/proc/cpuinfo`; 0 if unknown).
    pub logical_cpus: usize,
    /// Kernel release (`uname -r`).
    pub kernel_release: String,
    /// Kernel build string (`uname -v`).
    pub kernel_version: String,
    /// Preemption model.
    pub preemption: Preemption,
    /// Timer interrupt frequency CONFIG_HZ, Hz; `None` if the configuration is not readable.
    pub hz: Option<u32>,
    /// CPUs in full tickless mode (`nohz_full`), as the kernel lists them (e.g. `2-3`); empty: none.
    pub nohz_full: String,
    /// Built with CONFIG_NO_HZ_FULL.
    pub no_hz_full_built: Option<bool>,
    /// CPU frequency governor of cpu0; `None` without cpufreq (common in VMs).
    pub governor: Option<String>,
    /// Isolated CPUs (`isolcpus`), as the kernel lists them; empty: none.
    pub isolated_cpus: String,
    /// Virtualisation.
    pub virtualization: Virtualization,
}

/// `KEY=value` lines of a kernel configuration, `None` for an absent key; `# KEY is not set`
/// reads as `n`.
pub fn kernel_config_value<'a>(config: &'a str, key: &str) -> Option<&'a str> {
    for line in config.lines() {
        let line = line.trim();
        if let Some(rest) = line.strip_prefix(key)
            && let Some(value) = rest.strip_prefix('=')
        {
            return Some(value.trim_matches('"'));
        }
        if line.strip_prefix("# ").and_then(|l| l.strip_prefix(key)) == Some(" is not set") {
            return Some("n");
        }
    }
    None
}

fn config_yes(config: &str, key: &str) -> bool {
    kernel_config_value(config, key) == Some("y")
}

/// The CPU model and the number of logical CPUs of a `/proc/cpuinfo`.
pub fn parse_cpuinfo(cpuinfo: &str) -> (String, usize, bool) {
    let mut model = None;
    let mut cpus = 0;
    let mut hypervisor = false;
    for line in cpuinfo.lines() {
        let Some((key, value)) = line.split_once(':') else {
            continue;
        };
        match key.trim() {
            "processor" => cpus += 1,
            // x86 says `model name`; arm64 says `CPU part` only, some boards `Hardware`/`Model`.
            "model name" | "Model" | "Hardware" if model.is_none() => {
                model = Some(value.trim().to_owned());
            }
            "flags" => hypervisor |= value.split_whitespace().any(|f| f == "hypervisor"),
            _ => {}
        }
    }
    (model.unwrap_or_else(|| "unknown".into()), cpus, hypervisor)
}

/// The current mode of `/sys/kernel/debug/sched/preempt`: the word in parentheses.
fn dynamic_mode(text: &str) -> Option<PreemptionModel> {
    let start = text.find('(')?;
    let end = text[start..].find(')')? + start;
    mode_by_name(&text[start + 1..end])
}

fn mode_by_name(name: &str) -> Option<PreemptionModel> {
    match name.trim() {
        "none" => Some(PreemptionModel::None),
        "voluntary" => Some(PreemptionModel::Voluntary),
        "full" => Some(PreemptionModel::Full),
        // `lazy` (6.13+) preempts like full for RT tasks.
        "lazy" => Some(PreemptionModel::Full),
        _ => None,
    }
}

/// The preemption model, from the most direct source available.
pub fn preemption(sources: &MachineSources) -> Preemption {
    let version = sources.kernel_version.as_deref().unwrap_or("");
    let config = sources.kernel_config.as_deref();
    let dynamic = config
        .map(|c| config_yes(c, "CONFIG_PREEMPT_DYNAMIC"))
        .unwrap_or(false)
        || version.contains("PREEMPT_DYNAMIC");
    let found = |model, source: &str| Preemption {
        model,
        dynamic,
        source: source.to_owned(),
    };
    if sources.sys_kernel_realtime.as_deref().map(str::trim) == Some("1")
        || config.is_some_and(|c| config_yes(c, "CONFIG_PREEMPT_RT"))
        || version.contains("PREEMPT_RT")
    {
        let source = if sources.sys_kernel_realtime.is_some() {
            "sys_kernel_realtime"
        } else if config.is_some() {
            "kernel_config"
        } else {
            "kernel_version"
        };
        return found(PreemptionModel::Rt, source);
    }
    if dynamic {
        if let Some(model) = sources.sched_preempt.as_deref().and_then(dynamic_mode) {
            return found(model, "debugfs");
        }
        if let Some(model) = sources.cmdline.as_deref().and_then(|c| {
            c.split_whitespace()
                .find_map(|w| w.strip_prefix("preempt="))
                .and_then(mode_by_name)
        }) {
            return found(model, "cmdline");
        }
    }
    if let Some(config) = config {
        // With PREEMPT_DYNAMIC these name the boot default.
        for (key, model) in [
            ("CONFIG_PREEMPT", PreemptionModel::Full),
            ("CONFIG_PREEMPT_LAZY", PreemptionModel::Full),
            ("CONFIG_PREEMPT_VOLUNTARY", PreemptionModel::Voluntary),
            ("CONFIG_PREEMPT_NONE", PreemptionModel::None),
        ] {
            if config_yes(config, key) {
                return found(model, "kernel_config");
            }
        }
    }
    if version.contains("PREEMPT ") || version.ends_with("PREEMPT") {
        return found(PreemptionModel::Full, "kernel_version");
    }
    found(PreemptionModel::Unknown, "none")
}

/// Whether this is a guest, and why.
pub fn virtualization(sources: &MachineSources, hypervisor_flag: bool) -> Virtualization {
    let mut evidence = Vec::new();
    if hypervisor_flag {
        evidence.push("`hypervisor` CPU flag".to_owned());
    }
    if let Some(product) = &sources.dmi_product {
        let lower = product.to_lowercase();
        if [
            "qemu",
            "kvm",
            "vmware",
            "virtualbox",
            "xen",
            "hyper-v",
            "virtual machine",
            "amazon ec2",
            "google compute",
            "cloud hypervisor",
            "firecracker",
        ]
        .iter()
        .any(|k| lower.contains(k))
        {
            evidence.push(format!("DMI product `{}`", product.trim()));
        }
    }
    if let Some(kind) = &sources.hypervisor_type
        && !kind.trim().is_empty()
    {
        evidence.push(format!("/sys/hypervisor/type `{}`", kind.trim()));
    }
    Virtualization {
        virtual_machine: !evidence.is_empty(),
        evidence,
    }
}

fn trimmed(text: &Option<String>) -> String {
    text.as_deref().map(str::trim).unwrap_or("").to_owned()
}

impl MachineInfo {
    /// Interprets the sources (pure).
    pub fn from_sources(sources: &MachineSources) -> Self {
        let (cpu_model, logical_cpus, hypervisor_flag) =
            parse_cpuinfo(sources.cpuinfo.as_deref().unwrap_or(""));
        let config = sources.kernel_config.as_deref();
        Self {
            cpu_model,
            logical_cpus,
            kernel_release: trimmed(&sources.osrelease),
            kernel_version: trimmed(&sources.kernel_version),
            preemption: preemption(sources),
            hz: config
                .and_then(|c| kernel_config_value(c, "CONFIG_HZ"))
                .and_then(|v| v.parse().ok()),
            nohz_full: trimmed(&sources.nohz_full).replace("(null)", ""),
            no_hz_full_built: config.map(|c| config_yes(c, "CONFIG_NO_HZ_FULL")),
            governor: sources.governor.as_deref().map(|g| g.trim().to_owned()),
            isolated_cpus: trimmed(&sources.isolated),
            virtualization: virtualization(sources, hypervisor_flag),
        }
    }

    /// This machine.
    pub fn probe() -> Self {
        Self::from_sources(&MachineSources::read())
    }

    /// The preemption model as printed: `none, PREEMPT_DYNAMIC (from kernel_config)`.
    pub fn preemption_text(&self) -> String {
        let p = &self.preemption;
        let dynamic = if p.dynamic { ", PREEMPT_DYNAMIC" } else { "" };
        format!("{}{dynamic} (from {})", p.model.name(), p.source)
    }

    /// NO_HZ_FULL as printed: the tickless CPUs, or whether the kernel was built with it.
    pub fn nohz_full_text(&self) -> String {
        match (self.no_hz_full_built, self.nohz_full.as_str()) {
            (_, cpus) if !cpus.is_empty() => format!("CPUs {cpus}"),
            (Some(true), _) => "built, no CPU set".into(),
            (Some(false), _) => "not built".into(),
            (None, _) => "unknown".into(),
        }
    }

    /// The isolated CPUs as printed (`none` when there are none).
    pub fn isolated_cpus_text(&self) -> String {
        if self.isolated_cpus.is_empty() {
            "none".into()
        } else {
            self.isolated_cpus.clone()
        }
    }

    /// Virtualisation as printed: `VM (evidence)` or `none detected`.
    pub fn virtualization_text(&self) -> String {
        if self.virtualization.virtual_machine {
            format!("VM ({})", self.virtualization.evidence.join(", "))
        } else {
            "none detected".into()
        }
    }

    /// `(label, value)` rows of the machine block, in the order reports print them.
    pub fn rows(&self) -> Vec<(&'static str, String)> {
        vec![
            ("CPU", self.cpu_model.clone()),
            ("logical CPUs", self.logical_cpus.to_string()),
            (
                "kernel",
                format!("{} {}", self.kernel_release, self.kernel_version),
            ),
            ("preemption", self.preemption_text()),
            (
                "HZ",
                self.hz
                    .map_or_else(|| "unknown".into(), |hz| hz.to_string()),
            ),
            ("NO_HZ_FULL", self.nohz_full_text()),
            (
                "governor",
                self.governor
                    .clone()
                    .unwrap_or_else(|| "none (no cpufreq)".into()),
            ),
            ("isolated CPUs", self.isolated_cpus_text()),
            ("virtualisation", self.virtualization_text()),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CPUINFO_VM: &str = "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC\nflags\t\t: fpu vme hypervisor lahf_lm\n\nprocessor\t: 1\nmodel name\t: AMD EPYC\nflags\t\t: fpu vme hypervisor\n";
    const CPUINFO_METAL: &str = "processor\t: 0\nmodel name\t: Intel(R) Core(TM) i7-8700 CPU @ 3.20GHz\nflags\t\t: fpu vme sse2\n";

    fn sources() -> MachineSources {
        MachineSources {
            cpuinfo: Some(CPUINFO_VM.into()),
            osrelease: Some("6.18.44\n".into()),
            kernel_version: Some("#1 SMP PREEMPT_DYNAMIC @0\n".into()),
            kernel_config: Some(
                "CONFIG_PREEMPT_BUILD=y\nCONFIG_PREEMPT_NONE=y\n# CONFIG_PREEMPT_VOLUNTARY is not set\nCONFIG_PREEMPT_DYNAMIC=y\nCONFIG_HZ_250=y\nCONFIG_HZ=250\n# CONFIG_NO_HZ_FULL is not set\n"
                    .into(),
            ),
            ..MachineSources::default()
        }
    }

    #[test]
    fn a_dynamic_kernel_without_debugfs_reports_its_build_default() {
        let info = MachineInfo::from_sources(&sources());
        assert_eq!(info.cpu_model, "AMD EPYC");
        assert_eq!(info.logical_cpus, 2);
        assert_eq!(info.hz, Some(250));
        assert_eq!(info.no_hz_full_built, Some(false));
        assert_eq!(info.preemption.model, PreemptionModel::None);
        assert!(info.preemption.dynamic);
        assert_eq!(info.preemption.source, "kernel_config");
        assert!(info.virtualization.virtual_machine);
        assert_eq!(info.governor, None);
    }

    #[test]
    fn debugfs_then_cmdline_name_the_dynamic_mode_in_effect() {
        let mut s = sources();
        s.cmdline = Some("root=/dev/sda1 preempt=full quiet".into());
        assert_eq!(preemption(&s).model, PreemptionModel::Full);
        assert_eq!(preemption(&s).source, "cmdline");
        s.sched_preempt = Some("none (voluntary) full\n".into());
        assert_eq!(preemption(&s).model, PreemptionModel::Voluntary);
        assert_eq!(preemption(&s).source, "debugfs");
    }

    #[test]
    fn preempt_rt_is_recognised_from_each_source() {
        let mut s = MachineSources {
            sys_kernel_realtime: Some("1\n".into()),
            ..MachineSources::default()
        };
        assert_eq!(preemption(&s).model, PreemptionModel::Rt);
        s.sys_kernel_realtime = None;
        s.kernel_version = Some("#1 SMP PREEMPT_RT Debian 6.1.69-1".into());
        assert_eq!(preemption(&s).model, PreemptionModel::Rt);
        s.kernel_version = None;
        s.kernel_config = Some("CONFIG_PREEMPT_RT=y\n".into());
        assert_eq!(preemption(&s).model, PreemptionModel::Rt);
        s.kernel_config = None;
        assert_eq!(preemption(&s).model, PreemptionModel::Unknown);
        s.kernel_version = Some("#1 SMP PREEMPT Tue".into());
        assert_eq!(preemption(&s).model, PreemptionModel::Full);
    }

    #[test]
    fn bare_metal_with_isolated_tickless_cpus_and_a_governor() {
        let s = MachineSources {
            cpuinfo: Some(CPUINFO_METAL.into()),
            kernel_config: Some("CONFIG_PREEMPT=y\nCONFIG_HZ=1000\nCONFIG_NO_HZ_FULL=y\n".into()),
            governor: Some("performance\n".into()),
            isolated: Some("2-3\n".into()),
            nohz_full: Some("2-3\n".into()),
            dmi_product: Some("Dell Inc. OptiPlex 7060".into()),
            ..MachineSources::default()
        };
        let info = MachineInfo::from_sources(&s);
        assert!(!info.virtualization.virtual_machine);
        assert_eq!(info.preemption.model, PreemptionModel::Full);
        assert_eq!(info.hz, Some(1000));
        assert_eq!(info.isolated_cpus, "2-3");
        assert_eq!(info.governor.as_deref(), Some("performance"));
        let rows = info.rows();
        assert!(
            rows.iter()
                .any(|(k, v)| *k == "NO_HZ_FULL" && v == "CPUs 2-3")
        );
    }

    #[test]
    fn sources_are_read_from_a_fixture_tree() {
        let dir = tempfile::tempdir().unwrap();
        let put = |p: &str, text: &str| {
            let path = dir.path().join(p);
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(path, text).unwrap();
        };
        put("proc/cpuinfo", CPUINFO_METAL);
        put("proc/sys/kernel/osrelease", "6.1.0-rt\n");
        put(
            "boot/config-6.1.0-rt",
            "CONFIG_PREEMPT_RT=y\nCONFIG_HZ=1000\n",
        );
        put("sys/class/dmi/id/sys_vendor", "QEMU\n");
        put(
            "sys/class/dmi/id/product_name",
            "Standard PC (Q35 + ICH9, 2009)\n",
        );
        let info = MachineInfo::from_sources(&MachineSources::read_from(dir.path()));
        assert_eq!(info.preemption.model, PreemptionModel::Rt);
        assert_eq!(info.hz, Some(1000));
        assert!(
            info.virtualization.virtual_machine,
            "{:?}",
            info.virtualization
        );
    }
}
