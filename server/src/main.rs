fn main() {
    eprintln!("sdpgd-server: not wired yet");
    std::process::exit(2);
}
